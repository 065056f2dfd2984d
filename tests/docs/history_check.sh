#!/usr/bin/env bash
# The repository speaks of the product, not of how it was made (git history keeps that): no
# references to numbered work sessions or issues anywhere, and no dates in code, CMake, proto,
# config or script files (measured figures and their dates belong in docs/).
# Usage: history_check.sh SOURCE_DIR
set -euo pipefail
cd "$1"
self=tests/docs/history_check.sh
status=0
if git grep -nIE '\b([Ww]ork )?[Ss]ession [0-9]+\b|\b[Ii]ssues? #?[0-9]+\b|\b[Ii]tems? [0-9]+\b' -- . ":!$self"; then
  echo "history_check: FAIL: references to numbered work sessions, issues or items (above)" >&2
  status=1
fi
if git grep -nIE '\b20[2-9][0-9]-[01][0-9]-[0-3][0-9]\b' -- '*.cc' '*.h' '*.proto' '*.sh' '*.py' '*.cmake' \
     '*CMakeLists.txt' '*.textproto' '*.supp' Makefile Dockerfile ":!$self"; then
  echo "history_check: FAIL: dates in code, CMake, config or script files (above): say what and why, not when" >&2
  status=1
fi
[ "$status" -eq 0 ] && echo "history_check: PASS"
exit "$status"
