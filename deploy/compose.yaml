# Two instances of the service on one PostgreSQL, behind nothing but their own ports (put
# any load balancer in front: every route works on every instance).
#   docker compose -f deploy/compose.yaml up --build
#   curl -s localhost:8081/readyz; curl -s localhost:8082/readyz
# A job submitted to one instance may run on either; its status, events and cancel work on
# both. Stop an instance (docker compose kill planner-a) and the other takes its running
# jobs once their lease (ABLATION_LEASE_S) has run out; a graceful stop hands them back at once.
name: ablation-planner

x-planner: &planner
  build:
    context: ..
    dockerfile: Dockerfile
  environment:
    ABLATION_DATABASE_URL: postgres://ablation:ablation@postgres:5432/ablation
    ABLATION_WORKERS: "2"
    ABLATION_LEASE_S: "30"
    RUST_LOG: info
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped
  stop_grace_period: 20s

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: ablation
      POSTGRES_PASSWORD: ablation
      POSTGRES_DB: ablation
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ablation -d ablation"]
      interval: 2s
      timeout: 3s
      retries: 30

  planner-a:
    <<: *planner
    ports:
      - "127.0.0.1:8081:8080"

  planner-b:
    <<: *planner
    ports:
      - "127.0.0.1:8082:8080"

volumes:
  pgdata:
