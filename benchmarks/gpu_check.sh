#!/bin/sh
# The prepared GPU check (see benchmarks/gpu_check.py); results go to $OUT or ./gpu_check_out.
cd "$(dirname "$0")/.." && exec "${PYTHON:-python3}" benchmarks/gpu_check.py --out "${OUT:-gpu_check_out}" "$@"
