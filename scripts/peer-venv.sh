#!/usr/bin/env bash
# Create or reuse .venv-peer for the RecurrentPPO peer benchmark (studies/data_efficiency/peer_ppo.py): mpen itself plus
# the `benchmarks` extra (torch CPU, sb3-contrib), pinned by requirements.lock.
# Kept apart from .venv so that neither the tests nor CI install torch.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-peer"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
    echo "mpen: creating $venv" >&2
    "$python" -m venv "$venv"
fi
stamp="$venv/.mpen-installed"
want="$(cat "$root/pyproject.toml" "$root/requirements.lock" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "mpen: installing mpen[benchmarks] into $venv" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
        -c "$root/requirements.lock" -e "$root[benchmarks]" >&2
    echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
