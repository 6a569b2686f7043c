FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev cmake make && rm -rf /var/lib/apt/lists/*
WORKDIR /bench
COPY . .
RUN pip install --no-cache-dir . && hil build-fmu --fmi 2
