# ocptune on one host: PostgreSQL, the API, N queue workers, optuna-dashboard, one shared
# artifacts volume. From the repository root:
#   cp docker/.env.example docker/.env        # then change the secrets in it
#   docker compose -f docker/compose.yaml up -d --build --scale worker=4
# See docker/README.md.

name: ocptune

x-ocptune: &ocptune
  image: ocptune:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  volumes:
    - artifacts:/artifacts
  depends_on:
    postgres:
      condition: service_healthy

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: ${POSTGRES_USER}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD}
      POSTGRES_DB: ${POSTGRES_DB}
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      # $$: the variables of the container, not compose's
      test: ["CMD-SHELL", "pg_isready -U $$POSTGRES_USER -d $$POSTGRES_DB"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  api:
    <<: *ocptune
    # storage, token and artifacts directory from the environment (the API's settings)
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      OCPTUNE_STORAGE: ${OCPTUNE_STORAGE}
      OCPTUNE_API_TOKEN: ${OCPTUNE_API_TOKEN}
      OCPTUNE_ARTIFACTS: /artifacts
    ports:
      - "8000:8000"
    restart: unless-stopped

  worker:
    # scale with `--scale worker=N`; no --study: a queue worker takes the studies' work
    <<: *ocptune
    # the storage URL (with its password) comes from the environment, never from argv:
    # a process's arguments are visible to every user of the host (`ps`)
    command: ["worker", "--artifacts", "/artifacts"]
    environment:
      OCPTUNE_STORAGE: ${OCPTUNE_STORAGE}
    restart: on-failure

  dashboard:
    <<: *ocptune
    # --host 0.0.0.0 inside the container only: the port is published on the host's
    # loopback interface alone, because optuna-dashboard has no authentication and write
    # endpoints (it can delete studies). Reach it from elsewhere through an SSH tunnel.
    command: ["dashboard", "--host", "0.0.0.0", "--port", "8080", "--allow-remote",
              "--artifacts", "/artifacts"]
    environment:
      OCPTUNE_STORAGE: ${OCPTUNE_STORAGE}  # `ocptune dashboard` opens $OCPTUNE_STORAGE
    ports:
      - "127.0.0.1:8080:8080"
    restart: on-failure

volumes:
  postgres:
  artifacts:
