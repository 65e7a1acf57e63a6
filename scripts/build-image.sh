#!/usr/bin/env bash
# Build the a2pm service image (../Dockerfile) with buildah: no Docker engine, no image registry.
#
#   scripts/build-image.sh [TAG]            TAG defaults to localhost/a2pm:latest
#
# The base, by BASE:
#   unset                 Debian 12 (bookworm) made here by mmdebstrap with python3.11 (3.11.2),
#                         python3.11-venv, libglib2.0-0 and ca-certificates, so the build runs no
#                         apt; the tarball is cached in $A2PM_IMAGE_CACHE (default
#                         ~/.cache/a2pm-image) and imported once as localhost/a2pm-base:bookworm-<hash>
#   a file                a root filesystem tarball (imported the same way), or a `docker save` /
#                         OCI archive (used as docker-archive: / oci-archive:)
#   anything else         an image name buildah resolves (local storage, or a registry where one
#                         is reachable), e.g. BASE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu22.04
# This machine's pip settings (what `${PIP_PYTHON:-python3} -m pip config list` reports, PIP_*
# variables first: index URLs, find-links, constraints, certificate, trusted hosts, timeout) go
# in as the Dockerfile's PIP_* build arguments; every local path among them (a find-links folder,
# a file:// index, the constraints file, the CA bundle) is bind-mounted read-only under /mnt for
# the RUN steps (`buildah bud -v`), so the wheels on this disk (torch 2.14.1 lies in
# file:///opt/pypi-more/simple here) are read in place, never copied. The build history is
# omitted (it would hold the build arguments); at the end the script checks that the image has
# no PIP_* variable, no pip.conf and nothing under /mnt, and prints the build time and size.
# Other variables: CONTEXT (a folder to build instead of this checkout's files, e.g. a copy
# with a change to try), BUILDAH_BUD_ARGS (more `buildah bud` arguments, split on spaces),
# KEEP_CONTEXT=1 (keep the staged build context).
#
# Run it here (podman, root). What this machine needs, found by trying: crun refuses its hybrid
# cgroups (v1 controllers beside a cgroup2 mount), so use runc (Debian package `runc`); podman's
# default rlimits (1048576 open files) are above the hard limits and the process has no
# CAP_SYS_RESOURCE, and `--ulimit host` still sets them, so give limits at or under the hard ones;
# netavark's bridge needs iptables, so publish through slirp4netns (nothing added to the firewall):
#   podman run -d --name a2pm --runtime runc --network slirp4netns -p 127.0.0.1:8000:8000 \
#       --ulimit nofile=$(ulimit -Hn):$(ulimit -Hn) --ulimit nproc=32768:32768 localhost/a2pm:latest
#   curl http://127.0.0.1:8000/readyz; podman logs a2pm; podman rm -f a2pm
# (--network host works too: the service then listens on the host's port 8000 itself.) podman's
# HEALTHCHECK timers need systemd, absent here: it logs "unable to get systemd connection" and
# the container runs; `podman healthcheck run a2pm` runs the check by hand (status "healthy").
# tests/deploy/test_image.py builds and runs it this way (A2PM_IMAGE_TEST=1).
# Packages (root): apt-get install -y --no-install-recommends buildah mmdebstrap podman runc \
#   fuse-overlayfs uidmap slirp4netns
set -euo pipefail
cd "$(dirname "$0")/.."
TAG=${1:-localhost/a2pm:latest}
case "$TAG" in -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0;; esac
CACHE=${A2PM_IMAGE_CACHE:-$HOME/.cache/a2pm-image}
command -v buildah >/dev/null || { echo "build-image.sh: buildah is not installed (apt-get install buildah)" >&2; exit 2; }

start=$(date +%s)
WORK=$(mktemp -d "${TMPDIR:-/var/tmp}/a2pm-image.XXXXXX")
cleanup() { [ "${KEEP_CONTEXT:-0}" = 1 ] && echo "context kept in $WORK" || rm -rf "$WORK"; }
trap cleanup EXIT

# import a root filesystem tarball as a local image (PATH set: a bare tarball has no config)
import_rootfs() {  # TARBALL IMAGE
    local ctr
    ctr=$(buildah from scratch)
    buildah add --quiet "$ctr" "$1" / >/dev/null
    buildah config --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        --cmd /bin/bash "$ctr"
    buildah commit --quiet --rm --format docker "$ctr" "$2" >/dev/null
}

# -- the base
if [ -z "${BASE:-}" ]; then
    command -v mmdebstrap >/dev/null || { echo "build-image.sh: mmdebstrap is not installed (apt-get install mmdebstrap), or name a BASE" >&2; exit 2; }
    SUITE=bookworm
    PACKAGES=python3.11,python3.11-venv,libglib2.0-0,ca-certificates
    MIRRORS=("deb http://deb.debian.org/debian $SUITE main"
             "deb http://deb.debian.org/debian $SUITE-updates main"
             "deb http://deb.debian.org/debian-security $SUITE-security main")
    hash=$(printf '%s\n' apt "$SUITE" "$PACKAGES" "${MIRRORS[@]}" | sha256sum | cut -c1-12)
    BASE_IMAGE=localhost/a2pm-base:$SUITE-$hash
    BASE_TAR=$CACHE/debian-$SUITE-$hash.tar
    if buildah inspect --type image "$BASE_IMAGE" >/dev/null 2>&1; then
        echo "base: $BASE_IMAGE (in local storage)"
    else
        if [ ! -s "$BASE_TAR" ]; then
            mkdir -p "$CACHE"
            echo "base: mmdebstrap $SUITE -> $BASE_TAR"
            mmdebstrap --variant=apt --format=tar --include="$PACKAGES" "$SUITE" "$BASE_TAR.part" \
                "${MIRRORS[@]}"
            mv "$BASE_TAR.part" "$BASE_TAR"
        fi
        echo "base: importing $BASE_TAR as $BASE_IMAGE"
        import_rootfs "$BASE_TAR" "$BASE_IMAGE"
    fi
elif [ -f "$BASE" ]; then
    members=$(tar -tf "$BASE" 2>/dev/null | head -200 || true)
    if grep -qx 'manifest.json' <<<"$members"; then BASE_IMAGE=docker-archive:$(realpath "$BASE")
    elif grep -qx 'oci-layout' <<<"$members"; then BASE_IMAGE=oci-archive:$(realpath "$BASE")
    else
        BASE_IMAGE=localhost/a2pm-base:file-$( { realpath "$BASE"; stat -c %s.%Y "$BASE"; } | sha256sum | cut -c1-12)
        buildah inspect --type image "$BASE_IMAGE" >/dev/null 2>&1 || import_rootfs "$BASE" "$BASE_IMAGE"
    fi
    echo "base: $BASE_IMAGE (from $BASE)"
else
    BASE_IMAGE=$BASE
    echo "base: $BASE_IMAGE"
fi
base_done=$(date +%s)

# -- this machine's pip settings: PIP_* build arguments, local paths mounted under /mnt
# (a staged folder mounted on /mnt holds one empty mount point per path, so the image gets no
# stray folders; a file:// index is mounted with its parent, where its ../files links lead)
mkdir -p "$WORK/mnt"
PIP_LINES=$("${PIP_PYTHON:-python3}" - "$WORK/mnt" <<'EOF'
import ast, os, subprocess, sys

stage = sys.argv[1]
out = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True,
                     text=True, check=True).stdout
conf = {}
for section in ("global", "install", ":env:"):  # pip's own order: the later wins
    for line in out.splitlines():
        key, _, value = line.partition("=")
        if key.startswith(section + "."):
            conf[key[len(section) + 1:]] = ast.literal_eval(value)
conf.setdefault("default-timeout", conf.pop("timeout", None))
PASSED = ["index-url", "extra-index-url", "find-links", "no-index", "trusted-host", "cert",
          "constraint", "default-timeout", "retries", "proxy"]  # the Dockerfile's ARGs
mounts = {}

def local(token, index):
    """A local path or file:// URL -> its path in the build, mounted read-only."""
    url = token.startswith("file://")
    path = token[len("file://"):] if url else token
    if not path.startswith("/"):
        return token
    path = os.path.normpath(path)
    host = os.path.dirname(path) if index else path
    if not os.path.exists(host) or host == "/":
        return token  # nothing to mount: pip in the build says what it misses
    if host not in mounts:
        n = len(mounts)
        mounts[host] = f"/mnt/{n}" if os.path.isdir(host) else f"/mnt/{n}/{os.path.basename(host)}"
        os.makedirs(os.path.join(stage, str(n)))
        if not os.path.isdir(host):
            open(os.path.join(stage, str(n), os.path.basename(host)), "w").close()
    inside = mounts[host] + (path[len(host):] if index else "")
    return "file://" + inside if url else inside

for key, value in conf.items():
    if value is None:
        continue
    if key not in PASSED:
        if key != "disable-pip-version-check":
            print(f"NOTE pip setting {key} is not passed to the build", flush=True)
        continue
    index = key in ("index-url", "extra-index-url")
    value = " ".join(local(t, index) for t in str(value).split())
    print(f"ARG PIP_{key.upper().replace('-', '_')}={value}")
for host, inside in mounts.items():
    print(f"MOUNT {host}:{inside}:ro")
EOF
)
BUD_ARGS=(-v "$WORK/mnt:/mnt:ro")
while IFS= read -r line; do
    case "$line" in
        ARG\ *) BUD_ARGS+=(--build-arg "${line#ARG }"); echo "pip: ${line#ARG }";;
        MOUNT\ *) BUD_ARGS+=(-v "${line#MOUNT }"); echo "pip: mounted ${line#MOUNT }";;
        NOTE\ *) echo "pip: ${line#NOTE }";;
    esac
done <<<"$PIP_LINES"

# -- the build context: the checkout's files as git sees them (tracked and untracked, never
# what .gitignore ignores: no .venv, no caches), or CONTEXT, a folder given
if [ -n "${CONTEXT:-}" ]; then
    CTX=$(realpath "$CONTEXT")
else
    CTX=$WORK/context
    mkdir -p "$CTX"
    git ls-files -z --cached --others --exclude-standard \
        | tar --null --ignore-failed-read -T - -cf - 2>/dev/null | tar -xf - -C "$CTX"
fi

# shellcheck disable=SC2086
buildah bud --isolation chroot --format docker --omit-history --pull=false \
    --build-arg BASE="$BASE_IMAGE" "${BUD_ARGS[@]}" ${BUILDAH_BUD_ARGS:-} \
    -f "$CTX/Dockerfile" -t "$TAG" "$CTX"
built=$(date +%s)

# -- what the image must not keep: the pip settings of this machine
leaks=$(buildah inspect --type image --format '{{range .Docker.Config.Env}}{{println .}}{{end}}' "$TAG" | grep '^PIP_' || true)
ctr=$(buildah from --pull=false "$TAG")
root=$(buildah mount "$ctr")
for f in etc/pip.conf etc/xdg/pip root/.pip root/.config/pip app/.venv/pip.conf; do
    [ -e "$root/$f" ] && leaks="$leaks /$f"
done
[ -n "$(ls -A "$root/mnt" 2>/dev/null)" ] && leaks="$leaks /mnt/*"
buildah umount "$ctr" >/dev/null; buildah rm "$ctr" >/dev/null
[ -z "$leaks" ] || { echo "build-image.sh: the image keeps pip settings: $leaks" >&2; exit 1; }
[ -n "$(buildah inspect --type image --format '{{if .Docker.Config.Healthcheck}}yes{{end}}' "$TAG")" ] \
    || { echo "build-image.sh: the image has no HEALTHCHECK" >&2; exit 1; }

echo "image $TAG: no pip settings kept, HEALTHCHECK kept"
echo "base took $((base_done - start)) s, build $((built - base_done)) s, all $(( $(date +%s) - start )) s"
buildah images --format 'size {{.Size}} ({{.Name}}:{{.Tag}} {{.ID}})' "$TAG"
