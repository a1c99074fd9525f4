#!/usr/bin/env bash
# The interop test (interop/README.md): mergebed against the real zenoh-bridge-ros2dds and a
# robot on Cyclone DDS, on loopback. Run after the README's test command, which builds
# target/release/mergebed.
#
# The bridge takes 10-25 minutes to build on 2 cores, so it is built once into a cache outside
# the clone, keyed by what decides the binary (interop/bridge's manifest, lock file and source,
# and the Rust toolchain); the Python environment likewise, keyed by interop/requirements.txt.
# A later run with the same key reuses them. INTEROP_CACHE moves the cache.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
cache=${INTEROP_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/mergebed-interop}
mkdir -p "$cache"

mergebed=$root/target/release/mergebed
if [ ! -x "$mergebed" ]; then
    echo "interop: $mergebed is missing: run the README's test command (cargo test --release --workspace) first" >&2
    exit 1
fi

# cyclors (the plugin's Cyclone DDS) builds C with cmake and generates its bindings with
# bindgen, which needs libclang.
missing=()
command -v cmake >/dev/null 2>&1 || missing+=(cmake)
command -v clang >/dev/null 2>&1 || missing+=(clang)
dpkg-query -W -f='${Status}' libclang-dev 2>/dev/null | grep -q 'install ok installed' || missing+=(libclang-dev)
if [ ${#missing[@]} -gt 0 ]; then
    if command -v apt-get >/dev/null 2>&1; then
        echo "interop: installing ${missing[*]} from Debian's packages"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq cmake clang libclang-dev >/dev/null
    else
        echo "interop: ${missing[*]} missing and apt-get is not available to install them" >&2
        exit 1
    fi
fi

key=$( (cat interop/bridge/Cargo.toml interop/bridge/Cargo.lock interop/bridge/src/*.rs; rustc -V) | sha256sum | cut -c1-16)
bridge=$cache/bridge-$key/zenoh-bridge-ros2dds
if [ -x "$bridge" ]; then
    echo "interop: the bridge from the cache ($bridge)"
else
    echo "interop: building the bridge (zenoh-plugin-ros2dds from crates.io; 10-25 min on 2 cores)"
    t0=$(date +%s)
    # Its own target folder in the cache: an interrupted build goes on from where it was.
    cargo build --release --locked --manifest-path interop/bridge/Cargo.toml \
        --target-dir "$cache/target"
    mkdir -p "$cache/bridge-$key"
    cp "$cache/target/release/zenoh-bridge-ros2dds" "$bridge.tmp"
    mv "$bridge.tmp" "$bridge"
    echo "interop: the bridge built in $(( $(date +%s) - t0 )) s"
fi
"$bridge" --version

pykey=$( (cat interop/requirements.txt; python3 -V) | sha256sum | cut -c1-16)
venv=$cache/venv-$pykey
if [ ! -x "$venv/bin/python" ] || [ ! -f "$venv/.complete" ]; then
    echo "interop: making the Python environment ($venv)"
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --disable-pip-version-check -r interop/requirements.txt
    touch "$venv/.complete"
fi
"$venv/bin/python" -c 'import cyclonedds.domain'

python3 interop/run.py --bridge "$bridge" --python "$venv/bin/python" --mergebed "$mergebed"
