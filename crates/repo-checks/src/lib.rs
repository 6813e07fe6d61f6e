//! Tests only: see `tests/`. Checks the data manifests and the cluster scripts.
