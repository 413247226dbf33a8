# hvr container image: build with the same set-up script the README uses, ship only the binaries, their
# shared libraries, the assets, CA certificates and a static BusyBox (tar, kill, sh for kubectl cp/exec);
# no package manager; run as uid 10001.
#   deploy/build-image.sh [TAG]                 # podman, offline-capable: base from debootstrap, then smoke tests
#   docker build -f deploy/Dockerfile -t REGISTRY/hvr:TAG .
ARG DEBIAN=debian:12
FROM ${DEBIAN} AS build
ARG HVR_ISA=x86-64-v3
WORKDIR /src
COPY . /src
RUN HVR_ISA=${HVR_ISA} HVR_NO_TESTS=1 HVR_BUILD_DIR=/build bash tools/setup.sh build \
 && strip /build/server/hvr-server /build/client/hvr

# The runtime file system, collected in the build stage: ldd's closure of the two binaries at their
# Debian paths (~170 MB, most of it Embree, OpenVDB and oneDNN), assets, CA certificates, passwd, BusyBox.
RUN apt-get install -y -qq --no-install-recommends ca-certificates busybox-static >/dev/null \
 && bash deploy/collect-runtime.sh /rootfs /build/server/hvr-server /build/client/hvr \
 && cp -r /src/assets /rootfs/usr/share/hvr/assets

FROM scratch AS runtime
COPY --from=build /rootfs /
USER 10001:10001
EXPOSE 50051
ENV HVR_THREADS=0
# The ISA baseline is baked in at build time (HVR_ISA, default x86-64-v3: AVX2 + FMA); nodes must support it.
ENTRYPOINT ["/usr/local/bin/hvr-server"]
CMD ["--avatars", "/avatars", "--listen", "0.0.0.0:50051"]
