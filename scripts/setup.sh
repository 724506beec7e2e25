#!/usr/bin/env bash
# Prepares a virtual environment for PIPG in .venv (idempotent).
#
#   scripts/setup.sh          runtime dependencies (the demo, the CLI, the service)
#   scripts/setup.sh --test   also the test dependencies and Debian's Chromium
#
# PIPG_UPGRADE_PIP=1 also upgrades the venv's pip (needs the network; off by default).
#
# torch is installed first, on its own: a plain `torch` requirement would make
# pip pull a multi-GB CUDA build. On a machine without torch this installs
# torch==$PIPG_TORCH_VERSION (default 2.13.0, the CPU build these machines keep
# on local disk). GPU users: install your CUDA build into .venv first, e.g.
#   python3 -m venv .venv && .venv/bin/pip install torch --index-url https://download.pytorch.org/whl/cu128
# and this script keeps it.
set -euo pipefail
cd "$(dirname "$0")/.."

want_tests=0
[[ "${1:-}" == "--test" ]] && want_tests=1

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup: PIPG needs Python 3.11 or newer ($PY is $("$PY" --version 2>&1))." >&2
    exit 1
fi

if [[ ! -x .venv/bin/python ]]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
VPY=.venv/bin/python
# The venv's own pip installs PIPG; upgrading it is opt-in, as is pip's check for a newer pip:
# without a network both retry for seconds before giving up.
export PIP_DISABLE_PIP_VERSION_CHECK=1
if [[ ${PIPG_UPGRADE_PIP:-0} == 1 ]]; then
    "$VPY" -m pip install --quiet --upgrade pip
fi

# find_spec, not `import torch`: it answers in milliseconds instead of seconds.
if ! "$VPY" -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torch") is None)'; then
    echo "setup: installing torch==${PIPG_TORCH_VERSION:-2.13.0}"
    "$VPY" -m pip install --quiet "torch==${PIPG_TORCH_VERSION:-2.13.0}"
fi

# One marker records what was installed: the extras and the pyproject.toml they came from. A target
# that needs no more than that reinstalls nothing (`make test` then `make demo`); one that needs more
# installs the union, so the extras of the other target stay (`make demo` then `make test` then `make demo`).
marker=.venv/.pipg-installed
pyproject_sha=$("$VPY" -c 'import hashlib; print(hashlib.sha256(open("pyproject.toml", "rb").read()).hexdigest())')
installed_extras=$(sed -n 's/^extras=//p' "$marker" 2>/dev/null || true)
installed_sha=$(sed -n 's/^pyproject=//p' "$marker" 2>/dev/null || true)
extras=$installed_extras
if [[ $want_tests == 1 && ",$extras," != *",test,"* ]]; then
    extras=${extras:+$extras,}test
fi
if [[ $installed_sha != "$pyproject_sha" || $extras != "$installed_extras" ]] \
    || ! "$VPY" -c 'import importlib.metadata as m; m.distribution("pipg")' 2>/dev/null; then
    echo "setup: installing pipg${extras:+[$extras]} and its dependencies"
    rm -f "$marker" .venv/.pipg-installed\[*\]  # (the per-target markers of older checkouts)
    "$VPY" -m pip install --quiet -e ".${extras:+[$extras]}"
    printf 'extras=%s\npyproject=%s\n' "$extras" "$pyproject_sha" >"$marker"
fi

# The browser test needs Chromium, and `ip` (iproute2) for its network namespace.
if [[ $want_tests == 1 ]]; then
    missing=()
    [[ -x /usr/bin/chromium ]] || missing+=(chromium)
    command -v ip >/dev/null || missing+=(iproute2)
    if [[ ${#missing[@]} -gt 0 ]]; then
        if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
            echo "setup: installing Debian's ${missing[*]} for the browser tests"
            DEBIAN_FRONTEND=noninteractive apt-get update -qq
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
        else
            echo "setup: the browser tests need ${missing[*]} (Debian: sudo apt-get install ${missing[*]}); they will be" \
                 "skipped, or fail where PIPG_REQUIRE_BROWSER=1." >&2
        fi
    fi
fi

# The Anny body model builds a cache once (about a minute); do it here, not in a test.
"$VPY" -m pipeline.body warm
