#!/bin/sh
# The cellguard image, from this checkout, without any registry:
#
#   deploy/container/build.sh [IMAGE]      (default cellguard:latest)
#
# Builds the base image first where it is missing (build-base.sh), the wheels of cellguard and its dependencies
# with the checkout's Python (its pip cache serves what it already downloaded), then deploy/Containerfile. An
# image built from the same sources (protocol/, services/, cells/, pyproject.toml, deploy/Containerfile) is kept.
set -eu
image=${1:-cellguard:latest}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
py=${PYTHON:-$repo/.venv/bin/python}
[ -x "$py" ] || py=python3
"$here/build-base.sh"
cd "$repo"
source=$(find protocol services cells pyproject.toml deploy/Containerfile -type f ! -name '*.pyc' | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-16)
if [ "$(docker image inspect -f '{{ index .Config.Labels "cellguard.source" }}' "$image" 2>/dev/null || true)" = "$source" ]; then
    echo "$image is up to date ($source)"
    exit 0
fi
ctx=$(mktemp -d)
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/wheels/deps" "$ctx/wheels/app"
"$py" -m pip wheel -q --wheel-dir "$ctx/wheels/deps" "$repo" >"$ctx/pip.log" 2>&1 || { tail -20 "$ctx/pip.log" >&2; exit 1; }
mv "$ctx"/wheels/deps/cellguard-*.whl "$ctx/wheels/app/"
cp -r cells "$ctx/cells"
cp deploy/Containerfile "$ctx/Containerfile"
# host network: pip may fetch a wheel the folder lacks (another Python in the base image than here)
docker build -q --network host --label "cellguard.source=$source" -t "$image" -f "$ctx/Containerfile" "$ctx" >/dev/null
echo "$image built ($source)"
