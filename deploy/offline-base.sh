#!/usr/bin/env bash
# For machines that reach no image registry: makes a stand-in for debian:<release>-slim, the
# runtime base of deploy/Dockerfile, from Debian's own archive with mmdebstrap, and imports it
# into podman under that name so `FROM debian:bookworm-slim` resolves without a pull.
#
#   deploy/offline-base.sh                 # podman's default storage
#   PODMAN="podman --storage-driver vfs" deploy/offline-base.sh
#
# Like the official slim image: Debian's Essential set plus passwd (the Dockerfile's useradd),
# without manuals, info pages, locales or docs (copyrights stay), with its PATH. Unlike it: no
# apt, and perl, which mmdebstrap's merged-/usr step pulls in, is purged again (the image needs
# neither).
# About 58 MB; 30 s. Needs mmdebstrap and root (or a user namespace).
set -euo pipefail
release=${DEBIAN_RELEASE:-bookworm}
tag=${1:-docker.io/library/debian:${release}-slim}
read -r -a podman <<<"${PODMAN:-podman}"
tar=$(mktemp --suffix=.tar)
trap 'rm -f "$tar"' EXIT
mmdebstrap --quiet --variant=essential --include=passwd,usr-is-merged \
  --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/info/*' \
  --dpkgopt='path-exclude=/usr/share/locale/*' --dpkgopt='path-exclude=/usr/share/doc/*' \
  --dpkgopt='path-include=/usr/share/doc/*/copyright' \
  --customize-hook='chroot "$1" dpkg --purge usrmerge libfile-find-rule-perl libnumber-compare-perl libtext-glob-perl perl libperl5.36 perl-modules-5.36 libgdbm-compat4 libgdbm6 >/dev/null' \
  "$release" "$tar"
# The official image's PATH and CMD: without PATH in the image config, a runtime that adds no
# default (podman kube play does not) cannot find `sh` or `sleep` by name (an initContainer's
# command, a preStop hook).
"${podman[@]}" import --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["bash"]' "$tar" "$tag" >/dev/null
echo "$tag"
