# The service on PostgreSQL and an S3-compatible object store (MinIO) for the flights' files and
# the jobs' artifacts, with a second worker process sharing the database and the bucket; each
# container has a data volume of its own (scratch, open uploads). From the repository root:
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

  s3:
    image: minio/minio
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: lidarmill
      MINIO_ROOT_PASSWORD: lidarmill-secret
    volumes:
      - objects:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 5s
      retries: 30

  # lidarmill does not create its bucket (serve and worker check it at their start)
  bucket:
    image: minio/mc
    depends_on:
      s3:
        condition: service_healthy
    entrypoint: ["sh", "-c", "mc alias set s3 http://s3:9000 lidarmill lidarmill-secret && mc mb --ignore-existing s3/lidarmill"]

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment: &lidarmill-env
      LIDARMILL_DATABASE_URL: postgres://lidarmill:lidarmill@db:5432/lidarmill
      LIDARMILL_STORAGE: s3://lidarmill
      LIDARMILL_S3_ENDPOINT: http://s3:9000
      AWS_ACCESS_KEY_ID: lidarmill
      AWS_SECRET_ACCESS_KEY: lidarmill-secret
      AWS_REGION: us-east-1
    command: ["serve", "--bind", "0.0.0.0:8080", "--data", "/var/lib/lidarmill", "--workers", "1"]
    ports:
      - "8080:8080"
    volumes:
      - data:/var/lib/lidarmill
    depends_on:
      db:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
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
    environment: *lidarmill-env
    command: ["worker", "--data", "/var/lib/lidarmill", "--workers", "1", "--name", "worker"]
    volumes:
      - worker-data:/var/lib/lidarmill
    depends_on:
      db:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    stop_grace_period: 60s

volumes:
  pgdata:
  objects:
  data:
  worker-data:
