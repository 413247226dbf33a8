# hvr container image: build with the same set-up script the README uses, ship only binaries,
# runtime libraries and assets, run as a non-root user.
#   docker build -f deploy/Dockerfile -t REGISTRY/hvr:TAG .
ARG DEBIAN=debian:12
FROM ${DEBIAN} AS build
ARG HVR_ISA=x86-64-v3
WORKDIR /src
COPY . /src
RUN HVR_ISA=${HVR_ISA} HVR_NO_TESTS=1 HVR_BUILD_DIR=/build bash tools/setup.sh build \
 && strip /build/server/hvr-server /build/client/hvr

FROM ${DEBIAN}-slim AS runtime
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libembree3-3 libtbb12 libopenimageio2.4 libopenexr-3-1-30 libimath-3-1-29 \
      libgrpc++1.51 libprotobuf32 zlib1g libssl3 libcpp-httplib0.11 libopenvdb10.0 ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home /var/lib/hvr --create-home hvr
COPY --from=build /build/server/hvr-server /build/client/hvr /usr/local/bin/
COPY --from=build /src/assets /usr/share/hvr/assets
USER 10001:10001
EXPOSE 50051
ENV HVR_THREADS=0
# The ISA baseline is baked in at build time (HVR_ISA, default x86-64-v3: AVX2 + FMA); nodes must support it.
ENTRYPOINT ["/usr/local/bin/hvr-server"]
CMD ["--avatars", "/avatars", "--listen", "0.0.0.0:50051"]
