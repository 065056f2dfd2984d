#!/usr/bin/env bash
# Formats every C++ file of the project with clang-format-14 and .clang-format (in place), or with
# --check lists the files that are not formatted and exits 1.
set -euo pipefail
cd "$(dirname "$0")/.."
mode=(-i)
[ "${1:-}" = "--check" ] && mode=(--dry-run -Werror)
git ls-files --cached --others --exclude-standard '*.h' '*.cc' | xargs clang-format-14 "${mode[@]}"
