# Shared set-up for scripts/demo and scripts/test: create .venv at the
# repository root if needed and install the project into it (editable).
# Sourced, not executed. Re-installs only when pyproject.toml changed.
set -euo pipefail
repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo_root/.venv"
python_bin="${PYTHON:-python3.11}"
command -v "$python_bin" >/dev/null 2>&1 || python_bin=python3
if [ ! -x "$venv/bin/python" ]; then
    echo "setting up $venv with $python_bin" >&2
    "$python_bin" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --upgrade pip
fi
stamp="$venv/.installed-$(sha1sum "$repo_root/pyproject.toml" | cut -c1-12)"
if [ ! -f "$stamp" ]; then
    echo "installing the project and its dependencies into $venv" >&2
    "$venv/bin/python" -m pip install --quiet -e "$repo_root[test]"
    rm -f "$venv"/.installed-*
    touch "$stamp"
fi
export PATH="$venv/bin:$PATH"
cd "$repo_root"
