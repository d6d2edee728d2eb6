#!/usr/bin/env bash
# Check what docs/flying.md "On a companion computer" claims: `pip install .` on each Python given, and
# that every runtime dependency (with its own dependencies) has a binary wheel for aarch64 Linux (a Raspberry
# Pi 4/5 on 64-bit Raspberry Pi OS, a Jetson on JetPack 5/6) for each of those Pythons.
#   tools/check_platforms.sh /path/to/python3.11 /path/to/python3.12 /path/to/python3.13
set -euo pipefail
usage="usage: tools/check_platforms.sh PYTHON [PYTHON ...]
  pip install . in a fresh venv of each PYTHON (companion --version, python -m companion, pyserial, no top-level
  sim, companion plan), then pip download --only-binary=:all: of every dependency for aarch64 and x86-64 Linux
  (glibc 2.31) for that Python's version. Prints what it found; writes nothing outside a temporary folder."
if [[ "${1:-}" == "-h" || "${1:-}" == "--help" ]]; then
    echo "$usage"
    exit 0
fi
src="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
deps=$(python3 -c "import tomllib; print(' '.join(tomllib.load(open('$src/pyproject.toml', 'rb'))['project']['dependencies']))")
for py in "$@"; do
    ver=$("$py" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    tag=${ver/./}
    echo "== Python $ver ($py)"
    "$py" -m venv "$work/venv$tag"
    v="$work/venv$tag/bin"
    "$v/python" -m pip install -q --upgrade pip
    "$v/python" -m pip install -q "$src"
    (cd "$work" && "$v/companion" --version && "$v/python" -m companion --version \
        && "$v/python" -c "import serial, companion.sim.shell; print('pyserial', serial.VERSION, '+ companion.sim')" \
        && if "$v/python" -c "import sim" 2>/dev/null; then echo "FAIL: a top-level sim module is installed"; exit 1; \
           else echo "no top-level sim module"; fi \
        && "$v/companion" plan "$src/missions/paper-fig6.json" | head -1)
    for arch in aarch64 x86_64; do
        # glibc 2.31 is the oldest of the targets (a Jetson on JetPack 5 = Ubuntu 20.04; Raspberry Pi OS
        # bookworm has 2.36): accept every manylinux tag up to it. --only-binary=:all: fails if any package of
        # the resolved set would have to be built from source.
        platforms=""
        for glibc in 2014 _2_17 _2_24 _2_27 _2_28 _2_31; do platforms="$platforms --platform manylinux${glibc}_$arch"; done
        platform="glibc 2.31 $arch"
        # shellcheck disable=SC2086
        if "$v/python" -m pip download -q --only-binary=:all: $platforms --python-version "$ver" \
                --implementation cp -d "$work/wheels-$tag-$arch" $deps >/dev/null 2>"$work/err"; then
            echo "$platform: every dependency has a wheel: $(ls "$work/wheels-$tag-$arch" | sed 's/-py3.*\|-cp3.*//' | tr '\n' ' ')"
        else
            echo "$platform: MISSING wheels: $(tail -2 "$work/err")"
        fi
    done
done
