# ctm-mcp: the simulated kitchen robot as an MCP server over streamable HTTP.
#
#   docker build -t ctm-mcp .
#   docker run --rm -p 8765:8765 -e CTM_MCP_AUTH_TOKEN="$(openssl rand -hex 24)" -v "$PWD/runs:/srv/runs" ctm-mcp
#
# Clients connect to http://localhost:8765/mcp with "Authorization: Bearer <token>". The server binds 0.0.0.0
# inside the container, so it refuses to start without a token. Host names other than localhost / 127.0.0.1 that
# clients use to reach it must be allowed: -e CTM_MCP_ALLOWED_HOSTS="robot.example,192.168.1.20".
FROM python:3.11-slim

# Headless rendering: MuJoCo renders offscreen through EGL (Mesa's software renderer, no GPU needed); OSMesa is the
# fallback (MUJOCO_GL=osmesa).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl

WORKDIR /opt/ctm-mcp
COPY pyproject.toml README.md ./
COPY ctm_mcp ./ctm_mcp
COPY schemas ./schemas
COPY robot ./robot
COPY ctm ./ctm
COPY server ./server
COPY evaluation ./evaluation

# pyproject pins torch==2.13.0; from PyPI that is the multi-GB CUDA build, so take the CPU wheel from PyTorch's own
# index first and let the package install reuse it.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install .

RUN useradd --create-home --uid 10001 robot && mkdir -p /srv/runs && chown robot /srv/runs
USER robot
WORKDIR /srv

EXPOSE 8765
CMD ["ctm-mcp-server", "--sim", "--http", "--host", "0.0.0.0", "--port", "8765", "--log-dir", "/srv/runs"]
