# Cusgail's images on the local Debian base (deploy/base-image.sh), from what
# deploy/build.sh stages in target/deploy: `runtime` holds every binary but
# the learner (replay, actors, the CLI: data jobs, healthchecks, `exp`);
# `learner` adds cusgail-learner and exactly the shared libraries it links
# (libtorch and the CUDA runtime of PyTorch's wheel, found by ldd; cuDNN's
# libraries too, which it loads at run time) — no Python.
FROM cusgail/base:bookworm AS runtime
COPY target/deploy/bin/cusgail target/deploy/bin/cusgail-replay target/deploy/bin/cusgail-actor /usr/local/bin/
# A fixed uid, so that orchestrators can require it (Kubernetes: runAsUser 10001).
# /tmp/iceoryx2 becomes the compose cluster's shared iceoryx2 volume, which
# takes this owner when Docker creates it.
RUN useradd --system --uid 10001 --user-group --create-home cusgail \
    && mkdir -p /data /tmp/iceoryx2 && chown cusgail:cusgail /data /tmp/iceoryx2
USER 10001:10001
WORKDIR /data

FROM runtime AS learner
COPY target/deploy/libtorch/ /opt/libtorch/
COPY target/deploy/bin/cusgail-learner /usr/local/bin/
# The binary's rpath names the build machine's .venv; here the libraries are in one folder.
ENV LD_LIBRARY_PATH=/opt/libtorch
