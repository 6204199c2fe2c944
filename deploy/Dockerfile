# fairgne container image: the ordinary two-stage build, for a machine that can pull base
# images from a registry.
#
#   docker build -f deploy/Dockerfile -t fairgne:latest .          # from the repository root
#   docker compose -f deploy/docker-compose.yml build                # the same, via compose
#
# Without a registry (air-gapped machines, this project's CI) use deploy/offline-image.sh,
# which builds the binaries on the host and the runtime stage from deploy/Dockerfile.runtime.
#
# Both base images are build arguments. They must be the same Debian release: the binaries
# link the build stage's glibc dynamically and need a runtime glibc at least as new.
# No `# syntax=` line and no RUN --mount: both would tie the file to BuildKit (the syntax
# line even makes BuildKit pull a frontend image); this builds with the legacy builder too.
ARG RUST_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
WORKDIR /src
# The workspace only; the repository's .dockerignore keeps target/, runs/ and .git out of
# the context.
COPY . .
RUN cargo build --release --locked --bins \
        -p fairgne-dual-coordinator -p fairgne-learner-service -p fairgne-actor -p fairgne \
    && mkdir -p /out/bin \
    && cp target/release/fairgne-dual-coordinator target/release/fairgne-learner \
          target/release/fairgne-actor target/release/fairgne /out/bin/

# Keep this stage in step with deploy/Dockerfile.runtime (the same steps, binaries from the
# build context instead of the build stage).
FROM ${RUNTIME_IMAGE} AS runtime
# One fixed uid for every container: iceoryx2 creates its shared-memory and service files
# mode 0600, so the learner and the actors must run as the same user to see each other.
ARG FAIRGNE_UID=10001
# curl: the healthcheck's HTTP/2 client (fairgne-healthcheck). A base that has it skips apt.
RUN set -eu; \
    if ! command -v curl >/dev/null; then \
        apt-get update; \
        apt-get install -y --no-install-recommends curl; \
        rm -rf /var/lib/apt/lists/*; \
    fi; \
    groupadd --system --gid "${FAIRGNE_UID}" fairgne; \
    useradd --system --uid "${FAIRGNE_UID}" --gid "${FAIRGNE_UID}" --no-create-home \
        --home-dir /var/lib/fairgne --shell /usr/sbin/nologin fairgne; \
    install -d -o fairgne -g fairgne -m 0755 \
        /var/lib/fairgne /var/lib/fairgne/runs /var/lib/fairgne/coordinator; \
    install -d -o fairgne -g fairgne -m 0700 /tmp/iceoryx2
COPY deploy/image/ /usr/local/bin/
COPY --from=build /out/bin/ /usr/local/bin/
# Numeric, so an orchestrator's "run as non-root" check can verify it without /etc/passwd.
USER ${FAIRGNE_UID}:${FAIRGNE_UID}
WORKDIR /var/lib/fairgne
CMD ["fairgne", "--help"]
