#!/usr/bin/env bash
# Set up mbq in ./.venv from a clean clone. Takes the CPU build of torch (never a multi-GB CUDA build).
#   scripts/setup.sh          runtime dependencies
#   scripts/setup.sh --test   plus the test dependencies and (as root, where missing) TeX Live for the
#                             report tests (and poppler-utils, whose pdftotext checks the compiled PDF)
set -euo pipefail
cd "$(dirname "$0")/.."
want_test=0
[ "${1:-}" = "--test" ] && want_test=1

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP=".venv/bin/python -m pip"
$PIP install -q --upgrade pip >/dev/null 2>&1 || true
# torch first and pinned, from the CPU index when the local wheel cache does not have it.
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  $PIP install -q "torch==2.13.0" 2>/dev/null \
    || $PIP install -q "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
fi
if [ "$want_test" = 1 ]; then
  $PIP install -q -e ".[test]"
  if { ! command -v pdflatex >/dev/null 2>&1 || ! command -v pdftotext >/dev/null 2>&1; } && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing TeX Live (pdflatex) and poppler-utils (pdftotext) for the report tests ..."
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq texlive-latex-base texlive-latex-recommended \
      texlive-latex-extra poppler-utils >/dev/null
  fi
else
  $PIP install -q -e .
fi
echo "mbq is set up in .venv ($(.venv/bin/mbq --version))"
