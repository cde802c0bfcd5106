# RTHO with PostgreSQL, the server (migrations first) and two simulated rig agents.
#   RTHO_AGENT_TOKEN=$(docker compose run --rm server rtho token create --role agent --name rigs)
#   docker compose up
# The same CLI and environment variables as in the README.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: rtho
      POSTGRES_DB: rtho
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-rtho-dev-only}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U rtho -d rtho"]
      interval: 2s
      retries: 30

  server:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      RTHO_DATABASE_URL: postgresql+psycopg://rtho:${POSTGRES_PASSWORD:-rtho-dev-only}@db:5432/rtho
      RTHO_DATA_DIR: /data
    volumes:
      - rthodata:/data
    ports:
      - "8000:8000"
    command: ["sh", "-c", "rtho db upgrade && rtho serve --host 0.0.0.0 --port 8000"]

  agent-table:
    build: .
    depends_on:
      - server
    environment:
      RTHO_TOKEN: ${RTHO_AGENT_TOKEN:-}
    command: ["rtho", "agent", "--server", "http://server:8000", "--rig", "sim-shake-table", "--name", "table-1", "--data-dir", "/agent"]

  agent-numerical:
    build: .
    depends_on:
      - server
    environment:
      RTHO_TOKEN: ${RTHO_AGENT_TOKEN:-}
    command: ["rtho", "agent", "--server", "http://server:8000", "--rig", "numerical", "--name", "numerical-1", "--data-dir", "/agent"]

volumes:
  pgdata:
  rthodata:
