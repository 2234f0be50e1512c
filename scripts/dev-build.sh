#!/usr/bin/env bash
# Build the Rust extension in place for development (no pip install):
# afterwards `PYTHONPATH=python python -m pytest` uses this checkout.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --lib --features python,pyo3/extension-module "$@"
cp target/release/libsolargonio.so python/solargonio/_core.abi3.so
