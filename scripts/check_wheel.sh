#!/usr/bin/env bash
# Checks that a plain (non-editable) install works away from the repository: builds a wheel
# from a copy of the working tree, installs it into a fresh virtual environment, and runs
# `cgen-tool demo` from a folder outside the repository. Offline: the new environment reuses
# the dependencies already installed in .venv (a .pth file adds .venv's site-packages after its
# own), and nothing is fetched. Prints one line `wheel check: ok (...)`, or a reason and exits 1.
#   bash scripts/check_wheel.sh          (PYTHON=... picks another environment than .venv)
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd -P)"
py="${PYTHON:-$repo/.venv/bin/python}"
tmp="$(mktemp -d "${TMPDIR:-/tmp}/cgen-wheel-check.XXXXXX")"
tmp="$(cd "$tmp" && pwd -P)"
trap 'rm -rf "$tmp"' EXIT

fail() {  # fail REASON [LOG]: the log's tail for context, then the reason as the last line
    if [ -n "${2:-}" ] && [ -s "$2" ]; then tail -n 15 "$2" | sed 's/^/  | /' >&2; fi
    echo "wheel check: FAILED: $1" >&2
    exit 1
}

[ -x "$py" ] || fail "no Python at $py (run make test first, or set PYTHON)"

# 1. A copy of what git would see (tracked and new files, not ignored ones), so the build
#    neither writes build/ or *.egg-info into the checkout nor picks up stray local files.
mkdir "$tmp/src"
if git -C "$repo" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
    (cd "$repo" && git ls-files -z --cached --others --exclude-standard \
        | while IFS= read -r -d '' f; do if [ -e "$f" ]; then printf '%s\0' "$f"; fi; done \
        | tar --null -T - -cf -) | tar -xf - -C "$tmp/src" \
        || fail "could not copy the working tree"
else
    (cd "$repo" && tar --exclude=./.venv --exclude=./out --exclude=./build -cf - .) \
        | tar -xf - -C "$tmp/src" || fail "could not copy the source folder"
fi

# 2. The wheel, built with .venv's setuptools (no isolation, no index).
"$py" -m pip wheel --quiet --no-deps --no-build-isolation --no-index -w "$tmp/dist" "$tmp/src" \
    >"$tmp/build.log" 2>&1 || fail "pip wheel failed" "$tmp/build.log"
wheel="$(ls "$tmp"/dist/*.whl 2>/dev/null | head -n 1)"
[ -n "$wheel" ] || fail "pip wheel wrote no wheel" "$tmp/build.log"

# 3. A fresh environment with the wheel installed before .venv is visible to it, so that pip
#    cannot mistake .venv's (editable) cgen-tool for this one; then .venv's packages after its own.
"$py" -m venv --without-pip "$tmp/venv" || fail "python -m venv failed"
venv_py="$tmp/venv/bin/python"
"$py" -m pip --python "$venv_py" install --quiet --no-deps --no-index "$wheel" \
    >"$tmp/install.log" 2>&1 || fail "pip install of $(basename "$wheel") failed" "$tmp/install.log"
site="$("$venv_py" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')"
"$py" -c 'import sysconfig; print(*sorted({sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}), sep="\n")' \
    >"$site/cgen_tool_check_deps.pth"

# 4. From a folder outside the repository, with nothing pointing back at it.
mkdir "$tmp/work"
cd "$tmp/work"
unset PYTHONPATH CGEN_TOOL_ROOT
export CGEN_TOOL_CACHE="$tmp/cache"

where="$("$venv_py" -c '
import cgen_tool
from cgen_tool.core.paths import model_dir, presets_dir
print(cgen_tool.__file__, model_dir(), presets_dir(), sep="\n")' 2>"$tmp/import.log")" \
    || fail "cannot import cgen_tool from the installed wheel" "$tmp/import.log"
{ read -r init; read -r models; read -r presets; } <<<"$where"
for path in "$init" "$models" "$presets"; do
    case "$path" in
        "$site"/cgen_tool/*) ;;
        *) fail "expected $path under the new environment's $site/cgen_tool" ;;
    esac
done
[ -f "$models/hand_anny.npz" ] && [ -f "$models/contactgen_cpu.pt" ] \
    || fail "the wheel lacks model/ (no hand_anny.npz or contactgen_cpu.pt in $models)"
[ -d "$presets/grasps" ] || fail "the wheel lacks presets/ (no $presets/grasps)"

start=$SECONDS
"$tmp/venv/bin/cgen-tool" demo --out "$tmp/out" >"$tmp/demo.log" 2>&1 \
    || fail "cgen-tool demo failed" "$tmp/demo.log"
for f in mug/stage.usda mug/grasps.json hands.png; do
    [ -s "$tmp/out/$f" ] || fail "cgen-tool demo wrote no $f" "$tmp/demo.log"
done

echo "wheel check: ok ($(basename "$wheel"); demo in $((SECONDS - start)) s, run outside the repo; cgen_tool imported from $init)"
