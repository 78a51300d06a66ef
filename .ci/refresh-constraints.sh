#!/usr/bin/env bash
# Re-pin constraints.txt from a venv in which `make test` has just passed:
#   rm -rf .venv-fresh && python3 -m venv .venv-fresh && .venv-fresh/bin/pip install torch==2.13.0 \
#     && .venv-fresh/bin/pip install -e '.[jax,gl,test]' && VENV=.venv-fresh make test \
#     && bash .ci/refresh-constraints.sh .venv-fresh
set -euo pipefail
venv=${1:-.venv}
cd "$(dirname "$0")/.."
{
  echo "# Versions the test suite was verified with (Python 3.11, x86_64 Linux, CPU torch)."
  echo "# The Makefile installs with -c constraints.txt; pyproject keeps ranges. Refresh: README, Reliability."
  echo "pip==$("$venv/bin/pip" --version | awk '{print $2}')"
  "$venv/bin/pip" freeze --exclude-editable | grep -v -E '^(-e |# Editable)' | sed -E 's/^(torch==[0-9.]+)\+cpu$/\1/'
} > constraints.txt
echo "wrote constraints.txt from $venv"
