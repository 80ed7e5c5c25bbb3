# recell in a container: `docker build -f deploy/Dockerfile -t recell .` from the
# project root (the build context is the whole source tree; see
# Dockerfile.dockerignore), then `docker run -p 8080:8080 recell`.
#
# Stage 1 builds the release binary; stage 2 is a slim Debian with the binary,
# the default model and the web page beside it (where `recell` looks for them),
# run as an unprivileged user.

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY models ./models
COPY web ./web
RUN cargo build --release --locked \
    && strip target/release/recell

FROM debian:bookworm-slim
# The binary finds models/ (the bundles it serves, the rigs) and web/ beside itself.
COPY --from=build /src/target/release/recell /opt/recell/recell
COPY --from=build /src/models/default /opt/recell/models/default
COPY --from=build /src/models/low-latency /opt/recell/models/low-latency
COPY --from=build /src/models/rigs /opt/recell/models/rigs
COPY --from=build /src/web /opt/recell/web
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin recell
USER 10001
ENV RECELL_ADDR=0.0.0.0:8080 \
    RECELL_LOG_FORMAT=json
EXPOSE 8080
# No curl in the image: bash's /dev/tcp asks /healthz.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && head -n1 <&3 | grep -q ' 200 '"]
# The server drains on SIGTERM: open sessions get `going_away` and their poses.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/opt/recell/recell"]
CMD ["serve"]
