# One image for every service of the fleet (router, sim, perception, policy, shore, trainer).
#
#   docker compose build                      a normal machine: python:3.11-slim and the package registry
#   ./fleet compose                           a machine without an image registry: makes a base image from
#                                             Debian packages, passes it as BASE (README "Docker compose")
#
# Two stages: the first installs the Python dependencies into /opt/venv (only pyproject.toml's list, so a
# code change reuses that layer); the second copies the venv and the code, and runs as user `fleet`.
# Optional inputs in deploy/local/ (never committed; `./fleet compose` stages them): wheels/*.whl, local
# wheels of pinned dependencies (e.g. the CPU torch), and ca.crt, the CA bundle pip must trust.
ARG BASE=python:3.11-slim

FROM ${BASE} AS deps
# torch==2.13.0: the CPU build from this index (the registry's default build pulls several GB of CUDA).
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /src
COPY pyproject.toml ./
# deploy/local* matches nothing on a normal machine; .gitignore is there so the COPY always has a source.
COPY deploy/.gitignore deploy/local* ./local/
RUN set -e; \
    if [ -f local/ca.crt ]; then export PIP_CERT=/src/local/ca.crt; fi; \
    python3 -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > requirements.txt; \
    python3 -m venv /opt/venv; \
    /opt/venv/bin/pip install --no-cache-dir --disable-pip-version-check --find-links local/wheels -r requirements.txt
# Parts no service loads (~225 MB): torch's tests and C++ headers (no torch.compile here), Open3D-ML's ops, examples.
RUN cd /opt/venv/lib/python3*/site-packages \
    && rm -rf torch/test torch/include open3d/open3d_tf_ops.so open3d/open3d_torch_ops.so open3d/examples

FROM ${BASE}
# Open3D needs libGL, libEGL and libgomp at import, and links libusb. A base that already has them
# (`./fleet compose` puts them in its Debian base) skips apt.
ARG SYSTEM_PACKAGES="libgl1 libegl1 libgomp1 libusb-1.0-0"
RUN set -e; missing=""; \
    for p in $SYSTEM_PACKAGES; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done; \
    if [ -n "$missing" ]; then \
        apt-get update && apt-get install -y --no-install-recommends $missing && rm -rf /var/lib/apt/lists/*; \
    fi; \
    echo "fleet:x:10001:10001:USV fleet twin:/home/fleet:/usr/sbin/nologin" >> /etc/passwd; \
    echo "fleet:x:10001:" >> /etc/group; \
    mkdir -p /home/fleet /data /run/fleet-secrets; \
    chown 10001:10001 /home/fleet /data /run/fleet-secrets
COPY --from=deps /opt/venv /opt/venv
WORKDIR /app
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY services ./services
COPY models ./models
COPY deploy/entrypoint.sh deploy/zenoh-router-acl.json5 ./deploy/
RUN chmod 755 /app/deploy/entrypoint.sh
# Named volumes take the owner of their mount point at first use: /data and /run/fleet-secrets are fleet's.
ENV PATH=/opt/venv/bin:$PATH PYTHONPATH=/app HOME=/home/fleet OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
USER 10001:10001
# Credentials are never in the image: compose's init service writes them into a volume (docs/security.md).
ENTRYPOINT ["/app/deploy/entrypoint.sh"]
CMD ["python", "-m", "services.fleet", "--help"]
