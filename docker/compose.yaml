# The service on PostgreSQL, with a second worker process sharing the database and the data
# volume. From the repository root:
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml exec api lidarmill token create --org my-company \
#       --data /var/lib/lidarmill
# then call http://localhost:8080/v1/... with `Authorization: Bearer <key>`.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: lidarmill
      POSTGRES_PASSWORD: lidarmill
      POSTGRES_DB: lidarmill
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lidarmill -d lidarmill"]
      interval: 2s
      timeout: 5s
      retries: 30

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      LIDARMILL_DATABASE_URL: postgres://lidarmill:lidarmill@db:5432/lidarmill
    command: ["serve", "--bind", "0.0.0.0:8080", "--data", "/var/lib/lidarmill", "--workers", "1"]
    ports:
      - "8080:8080"
    volumes:
      - data:/var/lib/lidarmill
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      # the binary asks /readyz itself: the image has no curl, and its /bin/sh (dash) has no
      # /dev/tcp
      test: ["CMD", "lidarmill", "health", "--url", "http://127.0.0.1:8080"]
      interval: 5s
      timeout: 3s
      retries: 10
    stop_grace_period: 60s

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      LIDARMILL_DATABASE_URL: postgres://lidarmill:lidarmill@db:5432/lidarmill
    command: ["worker", "--data", "/var/lib/lidarmill", "--workers", "1"]
    volumes:
      - data:/var/lib/lidarmill
    depends_on:
      db:
        condition: service_healthy
    stop_grace_period: 60s

volumes:
  pgdata:
  data:
