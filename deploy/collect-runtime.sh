#!/usr/bin/env bash
# Collects hvr's runtime file system into ROOT (the container image's only layer): the two binaries,
# the shared libraries they load (ldd's closure, at the paths the dynamic loader looks them up), the
# assets, CA certificates, a passwd entry for uid 10001 and BusyBox (static, ~2 MB) for the few tools
# kubectl needs inside a container: tar (kubectl cp), kill (kill -HUP 1 reloads avatars), sh. No package
# manager: the image is rebuilt (deploy/build-image.sh) to take library updates.
#   deploy/collect-runtime.sh ROOT BIN...
set -euo pipefail
root="$1"; shift
mkdir -p "$root"/usr/local/bin "$root"/usr/share/hvr "$root"/etc/ssl/certs "$root"/tmp "$root"/var/lib/hvr
chmod 1777 "$root"/tmp
# Debian 12 is merged-/usr: /lib, /lib64 and /bin are links into /usr, as on the build stage.
for d in lib lib64 bin sbin; do [ -e "$root/$d" ] || ln -s "usr/$d" "$root/$d"; done
mkdir -p "$root"/usr/lib/x86_64-linux-gnu "$root"/usr/lib64 "$root"/usr/bin
for b in "$@"; do install -m 0755 "$b" "$root/usr/local/bin/"; done
copy_lib() {  # the library's real file and every link name ldd printed for it
  local name="$1" real
  real="$(readlink -f "$name")"
  mkdir -p "$root$(dirname "$real")" "$root$(dirname "$name")"
  cp -n "$real" "$root$real"
  # (an absolute link: it resolves inside the image as on the build stage)
  [ "$real" = "$name" ] || [ -e "$root$name" ] || ln -s "$real" "$root$name"
}
for b in "$@"; do
  ldd "$b" | awk '/=> \//{print $3} /^\t\/[^ ]*ld-linux/{print $1}' | while read -r lib; do
    # /lib/x86_64-linux-gnu/X is /usr/lib/x86_64-linux-gnu/X in the image (the /lib link).
    copy_lib "${lib/#\/lib\//\/usr\/lib\/}"
  done
done
# oneTBB opens its allocator at run time when present (not in ldd's list); glibc's NSS modules are in libc.
for extra in /usr/lib/x86_64-linux-gnu/libtbbmalloc.so.2; do [ -e "$extra" ] && copy_lib "$extra"; done
cp /etc/ssl/certs/ca-certificates.crt "$root"/etc/ssl/certs/
if [ -x /bin/busybox ]; then
  install -m 0755 /bin/busybox "$root"/usr/bin/busybox
  for t in sh tar kill ls cat ps env mkdir cp mv rm; do ln -sf busybox "$root/usr/bin/$t"; done
fi
printf 'root:x:0:0:root:/root:/usr/sbin/nologin\nhvr:x:10001:10001:hvr:/var/lib/hvr:/usr/sbin/nologin\n' > "$root"/etc/passwd
printf 'root:x:0:\nhvr:x:10001:\n' > "$root"/etc/group
printf 'passwd: files\ngroup: files\nhosts: files dns\n' > "$root"/etc/nsswitch.conf
printf '127.0.0.1 localhost\n::1 localhost\n' > "$root"/etc/hosts
chown 10001:10001 "$root"/var/lib/hvr
