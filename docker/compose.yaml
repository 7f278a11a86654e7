# PostgreSQL, a one-shot schema upgrade, a one-shot library training, the controller and a simulator.
# Secrets come from docker/.env (copy docker/ftc.env.example); nothing secret is written here.
name: ftc

x-ftc-image: &ftc-image
  build:
    context: ..
    dockerfile: Dockerfile
  image: ftc:latest
  env_file: .env
  environment:
    FTC_DATABASE_URL: postgresql+psycopg://ftc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/ftc
    FTC_DATA_DIR: /var/lib/ftc

services:
  postgres:
    image: postgres:15
    env_file: .env
    environment:
      POSTGRES_USER: ftc
      POSTGRES_DB: ftc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ftc -d ftc"]
      interval: 5s
      timeout: 3s
      retries: 20

  migrate:
    <<: *ftc-image
    command: ["ftc", "db", "upgrade"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  train:
    <<: *ftc-image
    # Resumable: policies already in the library are skipped, so a second `up` costs nothing.
    command: ["ftc", "train", "--faults", "0,9,10,11,12", "--workers", "2"]
    restart: "no"
    depends_on:
      migrate:
        condition: service_completed_successfully

  controller:
    <<: *ftc-image
    command: ["ftc", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    volumes:
      - ftcdata:/var/lib/ftc
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
      train:
        condition: service_completed_successfully

  simulator:
    <<: *ftc-image
    command:
      - ftc
      - simulate
      - --controller
      - http://controller:8000
      - --plant-id
      - plant-1
      - --scenario
      - /app/scenarios/demo-leak.yaml
      - --realtime
      - "0"
    restart: "no"
    depends_on:
      controller:
        condition: service_healthy

volumes:
  pgdata:
  ftcdata:
