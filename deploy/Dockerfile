# The bunny-teleop image: every bunny service, one per container (docker-compose.yml).
#   docker build -f deploy/Dockerfile -t bunny-teleop:0.1.0 .      # context: the repository root
#   docker run --rm bunny-teleop:0.1.0 --help                      # ENTRYPOINT is `bunny`
# Installed exactly as the README's first command does: a venv and `pip install -c requirements.lock .`
# (the tested set of versions).
FROM python:3.11-slim-bookworm

# gcc: arm-control and hand-retarget compile their solvers and objectives to C on first start
# (cached in $BUNNY_CACHE_DIR);
# libegl1/libgl1: MuJoCo's offscreen cameras (robot-driver, sim.cameras.enabled=true).
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev libegl1 libgl1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY pyproject.toml README.md requirements.lock ./
COPY shared ./shared
COPY services ./services
RUN python3 -m venv /opt/bunny/venv \
 && /opt/bunny/venv/bin/pip install --no-cache-dir -c requirements.lock . \
 && /opt/bunny/venv/bin/bunny --help >/dev/null

# An unprivileged user; dialout opens the haptic gloves' and hands' serial ports.
RUN useradd --system --create-home --home-dir /var/lib/bunny --groups dialout bunny \
 && mkdir -p /var/cache/bunny /data/recordings /etc/bunny/tls \
 && chown bunny:bunny /var/cache/bunny /data/recordings
USER bunny
WORKDIR /var/lib/bunny
ENV PATH=/opt/bunny/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    BUNNY_CACHE_DIR=/var/cache/bunny \
    BUNNY_LOG_FORMAT=json \
    ZENOH_CONFIG=/etc/bunny/zenoh/client.json5
# Every service exits cleanly (robot-driver: e-stop first) within 2 s of SIGTERM.
STOPSIGNAL SIGTERM
ENTRYPOINT ["bunny"]
CMD ["--help"]
