# FARM Lab API server (simulated rig by default). Build: docker build -t farm-lab .
# Stage 1: the dashboard (frontend/, React + Vite)
FROM node:20-bookworm-slim AS dashboard
WORKDIR /frontend
COPY frontend/package.json frontend/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY frontend/ ./
RUN npm run build

# Stage 2: the server
FROM python:3.11-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    FARM_HOST=0.0.0.0 \
    FARM_PORT=8000 \
    FARM_VISER_PORT=8080 \
    FARM_DATA_DIR=/data \
    FARM_DASHBOARD_DIR=/app/frontend/dist

# EGL/Mesa for headless MuJoCo rendering, libusb for pyrealsense2
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri libgles2 libusb-1.0-0 ffmpeg curl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml requirements.lock README.md ./
COPY farm_core ./farm_core
COPY sim ./sim
COPY app ./app
COPY migrations ./migrations
COPY alembic.ini ./
# editable: the server finds migrations/ and frontend/dist next to the sources
RUN pip install -c requirements.lock -e . \
 && useradd --create-home --uid 1000 farm \
 && mkdir -p /data && chown farm /data
COPY --from=dashboard /frontend/dist ./frontend/dist

USER farm
VOLUME ["/data"]
EXPOSE 8000 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=5 \
  CMD curl -fsS "http://127.0.0.1:${FARM_PORT}/api/v1/health" || exit 1
# ONE worker process: the lab runtime owns the rig in this process
CMD ["farm", "serve"]
