# One image for the RTHO server and its rig agents; the command decides which runs.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY rtho ./rtho
COPY server ./server
COPY rig_agent ./rig_agent
COPY migrations ./migrations
COPY frontend ./frontend
RUN pip install --no-cache-dir -e .
ENV RTHO_DATA_DIR=/data
VOLUME ["/data"]
EXPOSE 8000
CMD ["rtho", "serve", "--host", "0.0.0.0", "--port", "8000"]
