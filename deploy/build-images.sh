#!/usr/bin/env bash
# Builds the cpl image from local content only: fills deploy/context/ with
# the release binaries, the shared libraries they link (as `ldd` lists
# them), a one-line /etc/passwd and /etc/group, and the Dockerfile; then
# builds it. `docker-compose -f deploy/docker-compose.yml build` builds the
# same context, so either works once the context is filled.
#
#   deploy/build-images.sh [--profile release|dev] [--bin-dir DIR] [--tag TAG]
#                          [--context DIR] [--no-docker]
#
#   --profile P   cargo profile to build (default release; dev is what the tests build)
#   --bin-dir D   take cpl-learner and cpl-actor from D instead of building them
#   --tag T       image tag (default $CPL_IMAGE or cpl:local)
#   --context C   the build context to fill (default $CPL_CONTEXT or deploy/context)
#   --no-docker   fill the context only
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
profile=release bin_dir="" tag="${CPL_IMAGE:-cpl:local}" ctx="${CPL_CONTEXT:-$here/context}" docker=1
while [ $# -gt 0 ]; do
    case "$1" in
        --profile) profile="$2"; shift 2 ;;
        --bin-dir) bin_dir="$2"; shift 2 ;;
        --tag) tag="$2"; shift 2 ;;
        --context) ctx="$2"; shift 2 ;;
        --no-docker) docker=0; shift ;;
        -h|--help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build-images.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

if [ -z "$bin_dir" ]; then
    (cd "$root" && cargo build --profile "$profile" -p cpl-learner -p cpl-actor)
    target="${CARGO_TARGET_DIR:-$root/target}"
    case "$profile" in dev) bin_dir="$target/debug" ;; *) bin_dir="$target/$profile" ;; esac
fi
for b in cpl-learner cpl-actor; do
    if [ ! -x "$bin_dir/$b" ]; then
        echo "build-images.sh: no executable $bin_dir/$b (build it, or pass --bin-dir)" >&2
        exit 1
    fi
done

rm -rf "$ctx"
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/rootfs/etc" "$ctx/rootfs/tmp/iceoryx2" "$ctx/state/var/lib/cpl"
chmod 1777 "$ctx/rootfs/tmp" "$ctx/rootfs/tmp/iceoryx2"
# What the image's user owns (the Dockerfile copies it with --chown).
touch "$ctx/state/var/lib/cpl/.keep"
cp "$bin_dir/cpl-learner" "$bin_dir/cpl-actor" "$ctx/rootfs/usr/local/bin/"
# Line tables are for debuggers on the host; symbols stay for backtraces.
if command -v strip >/dev/null; then
    strip --strip-debug "$ctx/rootfs/usr/local/bin/cpl-learner" "$ctx/rootfs/usr/local/bin/cpl-actor"
fi
# Every library either binary links, at the path the loader looks for it.
libs=$(for b in cpl-learner cpl-actor; do
    ldd "$bin_dir/$b" | awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }'
done | sort -u)
for lib in $libs; do
    mkdir -p "$ctx/rootfs$(dirname "$lib")"
    cp -L "$lib" "$ctx/rootfs$lib"
done
# iceoryx2 looks its user up; without an entry it warns on every start.
echo 'cpl:x:10001:10001:cpl:/var/lib/cpl:/nonexistent' > "$ctx/rootfs/etc/passwd"
echo 'cpl:x:10001:' > "$ctx/rootfs/etc/group"
cp "$here/Dockerfile" "$ctx/Dockerfile"
echo "build-images.sh: context $ctx ($(du -sh "$ctx" | cut -f1)) from $bin_dir"

# The token actors present, made once; mounted into the containers (unless
# CPL_TOKEN_FILE names another).
if [ -z "${CPL_TOKEN_FILE:-}" ] && [ ! -s "$here/secrets/token" ]; then
    mkdir -p "$here/secrets" && chmod 700 "$here/secrets"
    od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$here/secrets/token"
    # Readable by the image's user; the 0700 folder keeps other host users out.
    chmod 644 "$here/secrets/token"
    echo "build-images.sh: made a token in $here/secrets/token"
fi

if [ "$docker" = 1 ]; then
    docker build -q -t "$tag" "$ctx" >/dev/null
    echo "build-images.sh: built $tag ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.1f MB", $1/1e6}'))"
fi
