"""The bottom layer every stage stands on: errors, atomic output, defaults, progress, the
stage contract and the registry type. Nothing here imports a stage, the pipeline or
validation (``.ci/run`` checks it with import-linter), and nothing here imports numpy or
USD at module level, so the CLI can read the defaults and registries instantly.
"""

#: The package version (provenance in every layer; ``ibl-pipeline --version``).
__version__ = "0.1.0"
