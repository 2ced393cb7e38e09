# The oxemix binary on Debian 12 with FFmpeg's runtime libraries, and the shipped manifests
# (/opt/oxemix/manifests): the image docs/PIPELINE.md's Kubernetes example runs.
#   docker build -t oxemix .            (from the repository root)
#   docker run --rm -v /data:/data oxemix build --manifest /opt/oxemix/manifests/oxemix.toml ...
# crates/oxemix/tests/dockerfile.rs checks that it parses and that everything it copies exists.

# Build: the Rust toolchain the workspace asks for (rust-version in Cargo.toml), FFmpeg 5.1's
# development libraries and libclang (for ffmpeg-sys-next's bindgen), as scripts/setup-system
# installs them.
FROM rust:1.89-bookworm AS build
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libavfilter-dev \
        libavdevice-dev libswresample-dev libclang-dev pkg-config \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY crates ./crates
RUN cargo install --locked --path crates/oxemix --root /out

# Run: the libraries the binary links (libavcodec brings SVT-AV1, x264 and dav1d).
FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libavcodec59 libavformat59 libavutil57 libswscale6 ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /out/bin/oxemix /usr/local/bin/oxemix
COPY manifests /opt/oxemix/manifests
ENV SVT_LOG=1
ENTRYPOINT ["oxemix"]
