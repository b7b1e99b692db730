#!/usr/bin/env bash
# The test command (README, .ci/run): obtains libtorch if needed (cached outside the checkout), then
# checks formatting, runs clippy with warnings as errors, and runs the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/libtorch.sh --env)"
export XSTEREO_TEST_DEVICE="${XSTEREO_TEST_DEVICE:-auto}"
cargo fmt --check
cargo clippy --all-targets -- -D warnings
cargo test --all-targets "$@"
