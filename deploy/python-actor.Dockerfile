# herd's Python actor: `herd-actor` built with the Gymnasium bridge (`--features python`), on a
# Debian Python image with a venv holding Gymnasium and whatever environment packages you add.
# A separate file rather than a stage of deploy/Dockerfile: Docker's classic builder builds
# every stage up to the target, and this one needs base images the static image does not.
#
#   docker build -f deploy/python-actor.Dockerfile -t herd-python-actor:latest \
#       --build-arg PIP_PACKAGES="minatar==1.0.15 ale-py==0.12.1" .
#   docker run herd-python-actor:latest --learner http://LEARNER:50051
#
# What it needs: the `rust:<version>-bookworm` and `python:3.11-slim-bookworm` images (the
# bridge links the libpython3.11 of the runtime image's Debian release: build and run on the
# same Python minor version), and PyPI at build time. It cannot be built on a machine that
# cannot pull images (like the one herd's tests run on), so no test builds it; the static
# image (deploy/Dockerfile) stays Python-free.

ARG RUST_VERSION=1.95

FROM rust:${RUST_VERSION}-bookworm AS builder
RUN apt-get update && apt-get install -y --no-install-recommends python3-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN PYO3_PYTHON=/usr/bin/python3 cargo build --release --locked -p herd-actor --features python \
 && strip -o /herd-actor target/release/herd-actor

FROM debian:bookworm-slim AS runtime
ARG PIP_PACKAGES=""
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv libpython3.11 \
 && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir numpy==2.4.6 gymnasium==1.4.0 ${PIP_PACKAGES}
COPY --from=builder /herd-actor /usr/local/bin/herd-actor
# The embedded interpreter finds the venv's packages through VIRTUAL_ENV.
ENV VIRTUAL_ENV=/opt/venv RUST_LOG=info NO_COLOR=1
USER 65532:65532
ENTRYPOINT ["/usr/local/bin/herd-actor"]
