# rfid-pose with docker compose (docs/deployment.md). Run from the repository root or from docker/:
#
#   docker compose -f docker/docker-compose.yml --profile sim up        # no hardware: simulated reader
#   docker compose -f docker/docker-compose.yml --profile sim-llrp up   # the same with an LLRP network reader
#   docker compose -f docker/docker-compose.yml --profile hardware up -d  # reader and camera passed through
#   docker compose -f docker/docker-compose.yml --profile fleet up      # Mosquitto, two simulated stations, the fleet view
#
# The hardware and sim modes publish the service on port 8000 (RFID_POSE_PORT to change it): start one
# at a time. The fleet profile publishes the fleet view on 8090 (RFID_POSE_FLEET_PORT) and the stations
# on 8001, 8002.
# pml-store (nginx) runs in both. Needs Docker Compose 2.24 or later (optional env_file).
# tests/test_docker_compose.py cross-checks every command, path, port, env key and volume below.

name: rfid-pose

x-rfid-pose-image: &rfid-pose-image
  image: rfid-pose:local
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  init: true

services:
  pml-store:
    image: nginx:1.27-alpine
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
      - ../pml_store:/usr/share/nginx/pml_store:ro
    expose:
      - "8081"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8081/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 5s

  # Hardware mode: a serial reader and a V4L2 camera, settings from docker/rfid-pose.env.
  rfid-pose:
    <<: *rfid-pose-image
    profiles: ["hardware"]
    env_file:
      - path: rfid-pose.env
        required: false  # without it the service starts and says which setting is missing
    environment:
      RFID_POSE_PML__URL_TEMPLATE: "http://pml-store:8081/{epc}.xml"
    devices:
      - "${RFID_POSE_SERIAL_DEVICE:-/dev/ttyUSB0}:/dev/ttyUSB0"
      - "${RFID_POSE_VIDEO_DEVICE:-/dev/video0}:/dev/video0"
    group_add:
      - dialout
      - video
    volumes:
      - ./config:/etc/rfid-pose:ro
    ports:
      - "${RFID_POSE_PORT:-8000}:8000"
    depends_on:
      pml-store:
        condition: service_healthy

  # Simulation mode: the reader simulator on TCP, the synthetic camera rendering the same scene.
  reader-sim:
    <<: *rfid-pose-image
    profiles: ["sim"]
    command:
      - rfid-pose
      - reader-sim
      - --protocol
      - r2000
      - --tcp
      - "4001"
      - --host
      - 0.0.0.0
      - --control-port
      - "4002"
      - --no-stdin
      - --tag
      - "3034257BF7194E4000003039:1"
    expose:
      - "4001"
      - "4002"
    healthcheck:
      # The control channel answers "status" with "ok ...": the simulator is up (the reader port
      # is left alone, so the service stays its only client).
      test:
        - CMD
        - python
        - -c
        - "import socket; s = socket.create_connection(('127.0.0.1', 4002), 3); s.sendall(b'status\\n'); assert s.recv(256).startswith(b'ok')"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  rfid-pose-sim:
    <<: *rfid-pose-image
    profiles: ["sim"]
    environment:
      RFID_POSE_READER__PROTOCOL: r2000
      RFID_POSE_READER__URL: "socket://reader-sim:4001"
      RFID_POSE_PML__URL_TEMPLATE: "http://pml-store:8081/{epc}.xml"
      RFID_POSE_CAMERA__SOURCE: "synthetic:/etc/rfid-pose/sim-scene.json"
      # Required: the service listens on 0.0.0.0 and refuses to without a token. Generate one with
      # `python3 -c "import secrets; print(secrets.token_urlsafe(24))"` into docker/.env.
      RFID_POSE_API_TOKEN: "${RFID_POSE_API_TOKEN:?set RFID_POSE_API_TOKEN (8+ characters) in docker/.env or the shell}"
    volumes:
      - ./sim-scene.json:/etc/rfid-pose/sim-scene.json:ro
    ports:
      - "${RFID_POSE_PORT:-8000}:8000"
    depends_on:
      pml-store:
        condition: service_healthy
      reader-sim:
        condition: service_healthy

  # Simulation mode with a network reader: the LLRP reader simulator on LLRP's port 5084, the same
  # boxes and scene as the sim profile.
  reader-sim-llrp:
    <<: *rfid-pose-image
    profiles: ["sim-llrp"]
    command:
      - rfid-pose
      - reader-sim
      - --protocol
      - llrp
      - --tcp
      - "5084"
      - --host
      - 0.0.0.0
      - --control-port
      - "4002"
      - --no-stdin
      - --tag
      - "3034257BF7194E4000003039:1"
    expose:
      - "5084"
      - "4002"
    healthcheck:
      # As for reader-sim: ask the control channel, never the reader port (one LLRP client at a time).
      test:
        - CMD
        - python
        - -c
        - "import socket; s = socket.create_connection(('127.0.0.1', 4002), 3); s.sendall(b'status\\n'); assert s.recv(256).startswith(b'ok')"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 10s

  rfid-pose-sim-llrp:
    <<: *rfid-pose-image
    profiles: ["sim-llrp"]
    environment:
      RFID_POSE_READER__PROTOCOL: llrp
      RFID_POSE_READER__URL: "tcp://reader-sim-llrp:5084"
      RFID_POSE_READER__KEEPALIVE_S: "5"
      RFID_POSE_PML__URL_TEMPLATE: "http://pml-store:8081/{epc}.xml"
      RFID_POSE_CAMERA__SOURCE: "synthetic:/etc/rfid-pose/sim-scene.json"
      RFID_POSE_API_TOKEN: "${RFID_POSE_API_TOKEN:?set RFID_POSE_API_TOKEN (8+ characters) in docker/.env or the shell}"
    volumes:
      - ./sim-scene.json:/etc/rfid-pose/sim-scene.json:ro
    ports:
      - "${RFID_POSE_PORT:-8000}:8000"
    depends_on:
      pml-store:
        condition: service_healthy
      reader-sim-llrp:
        condition: service_healthy

  # Fleet mode (SPEC §14): Mosquitto, two simulated stations publishing their poses to it, and the
  # warehouse controller's view of both (`rfid-pose fleet`) on port 8090.
  mosquitto:
    image: eclipse-mosquitto:2
    profiles: ["fleet"]
    restart: unless-stopped
    volumes:
      - ./mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
    expose:
      - "1883"
    healthcheck:
      test: ["CMD", "mosquitto_sub", "-h", "127.0.0.1", "-p", "1883", "-t", "$$SYS/broker/uptime", "-C", "1", "-W", "3"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 5s

  station-a:
    <<: *rfid-pose-image
    profiles: ["fleet"]
    command: ["rfid-pose", "demo", "--host", "0.0.0.0", "--port", "8000", "--pml-dir", "/srv/pml_store", "--seed", "1"]
    environment:
      RFID_POSE_MQTT__URL: "mqtt://mosquitto:1883"
      RFID_POSE_STATION: station-a
      RFID_POSE_API_TOKEN: "${RFID_POSE_API_TOKEN:?set RFID_POSE_API_TOKEN (8+ characters) in docker/.env or the shell}"
    volumes:
      - ../pml_store:/srv/pml_store:ro
    ports:
      - "${RFID_POSE_STATION_A_PORT:-8001}:8000"
    depends_on:
      mosquitto:
        condition: service_healthy

  station-b:
    <<: *rfid-pose-image
    profiles: ["fleet"]
    command: ["rfid-pose", "demo", "--host", "0.0.0.0", "--port", "8000", "--pml-dir", "/srv/pml_store", "--seed", "2"]
    environment:
      RFID_POSE_MQTT__URL: "mqtt://mosquitto:1883"
      RFID_POSE_STATION: station-b
      RFID_POSE_API_TOKEN: "${RFID_POSE_API_TOKEN:?set RFID_POSE_API_TOKEN (8+ characters) in docker/.env or the shell}"
    volumes:
      - ../pml_store:/srv/pml_store:ro
    ports:
      - "${RFID_POSE_STATION_B_PORT:-8002}:8000"
    depends_on:
      mosquitto:
        condition: service_healthy

  fleet:
    <<: *rfid-pose-image
    profiles: ["fleet"]
    command: ["rfid-pose", "fleet", "--mqtt", "mqtt://mosquitto:1883", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      RFID_POSE_API_TOKEN: "${RFID_POSE_API_TOKEN:?set RFID_POSE_API_TOKEN (8+ characters) in docker/.env or the shell}"
    ports:
      - "${RFID_POSE_FLEET_PORT:-8090}:8000"
    depends_on:
      mosquitto:
        condition: service_healthy
