#!/usr/bin/env bash
# Create or reuse .venv-offline for the offline-RL peer (studies/offline_peer/d3rlpy_run.py): mpen itself
# plus torch (CPU) and d3rlpy, pinned here and by requirements.lock. Kept apart from .venv so that neither
# the tests nor CI install torch; prints the venv's python.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="$root/.venv-offline"
python="${PYTHON:-python3}"
pins=("torch==2.13.0" "d3rlpy==2.8.1")
# d3rlpy 2.8.1 pins gymnasium==1.0.0, mpen needs a later one; d3rlpy's offline training does not use
# gymnasium, so it goes in without its dependencies and those (but gymnasium) are installed beside it
d3rlpy_deps=("tqdm>=4.66.3" "h5py" "gym>=0.26.0" "click" "typing-extensions" "structlog" "colorama"
    "dataclasses-json" "scikit-learn")
if [ ! -x "$venv/bin/python" ]; then
    echo "offline_peer: creating $venv" >&2
    "$python" -m venv "$venv"
fi
stamp="$venv/.mpen-installed"
want="$( (cat "$root/pyproject.toml" "$root/requirements.lock"; echo "${pins[*]} ${d3rlpy_deps[*]}") \
    | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "offline_peer: installing mpen, ${pins[*]} into $venv" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
        -c "$root/requirements.lock" -e "$root" "${pins[0]}" "${d3rlpy_deps[@]}" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps "${pins[1]}" >&2
    echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
