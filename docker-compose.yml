# FARM Lab: the API (with the viser live view) on the simulated rig, and PostgreSQL.
#   docker compose up --build        then open the login URL printed in `docker compose logs api`
# The API binds 0.0.0.0 inside its container; the ports are published on the host's loopback only.
services:
  api:
    build: .
    image: farm-lab:latest
    environment:
      FARM_DATABASE_URL: postgresql+psycopg://farm:${FARM_DB_PASSWORD:-farm}@db:5432/farm
      FARM_DATA_DIR: /data
      FARM_RIG: ${FARM_RIG:-sim}
      FARM_HOST: 0.0.0.0
      FARM_PORT: "8000"
      FARM_VISER_PORT: "8080"
    ports:
      - "127.0.0.1:${FARM_PORT:-8000}:8000"
      - "127.0.0.1:${FARM_VISER_PORT:-8080}:8080"
    volumes:
      - farm-data:/data
    depends_on:
      db:
        condition: service_healthy
    restart: unless-stopped

  db:
    image: postgres:15
    environment:
      POSTGRES_USER: farm
      POSTGRES_PASSWORD: ${FARM_DB_PASSWORD:-farm}
      POSTGRES_DB: farm
    volumes:
      - farm-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U farm -d farm"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    restart: unless-stopped

volumes:
  farm-data:
  farm-db:
