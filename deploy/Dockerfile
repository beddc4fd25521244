# The Cusgail binaries on the local Debian base (deploy/base-image.sh).
# Built by deploy/build.sh after `cargo build --release --workspace`.
FROM cusgail/base:bookworm
COPY target/release/cusgail target/release/cusgail-replay /usr/local/bin/
RUN useradd --system --create-home cusgail && mkdir -p /data && chown cusgail /data
USER cusgail
WORKDIR /data
