# FusionKit mesh: one image for every service.
#
#   docker compose build                        (from the repository root; see docs/deployment.md)
#   docker build -f deploy/Dockerfile -t fusionkit-mesh:latest .
#
# A container runs one service, chosen by its command:
#   docker run --rm fusionkit-mesh python -m fusionkit_services.mesh_clock --help
# There is no ENTRYPOINT, so compose's `command:` is the whole command line; the default
# command prints the `fusionkit` help. Run it with `--init` (compose: `init: true`) so SIGTERM
# reaches Python, which shuts the service down cleanly.
FROM python:3.11-slim

LABEL org.opencontainers.image.title="fusionkit-mesh" \
      org.opencontainers.image.description="FusionKit multi-Kinect skeleton fusion as a Zenoh service mesh: every service of the mesh in one image" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="Apache-2.0" \
      org.opencontainers.image.documentation="docs/deployment.md"

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# libgomp1: the OpenMP runtime that the lightgbm wheel links against (absent from -slim).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

# The project stays in /opt/fusionkit (read-only to the service user): deploy/ is found there
# by relative path from the working directory. The shipped models are also package data of the
# wheel `pip install .` builds (fusionkit/data/models), so they are found from any directory.
WORKDIR /opt/fusionkit

# The dependencies first, in a layer of their own (read from pyproject.toml): a change to the
# code then rebuilds only the layers below, not the large wheels (onnxruntime, opencv, scipy).
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

COPY . .
RUN pip install --no-cache-dir .

# Services run unprivileged; state that must survive restarts (registrations, recordings)
# goes to /var/lib/fusionkit, which a compose volume can back.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/fusionkit --create-home \
        --shell /usr/sbin/nologin fusionkit
USER fusionkit

# Zenoh sessions (tcp); 7446/udp is not used, multicast scouting is off in deploy/zenoh/.
EXPOSE 7447/tcp

CMD ["fusionkit", "--help"]
