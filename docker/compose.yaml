# bonestream + mosquitto. Check with: docker compose -f docker/compose.yaml config
services:
  mosquitto:
    image: eclipse-mosquitto:2
    command: ["mosquitto", "-c", "/mosquitto-no-auth.conf"]
    ports:
      - "127.0.0.1:1883:1883"
  bonestream:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    depends_on:
      - mosquitto
    volumes:
      - ./bonestream.toml:/etc/bonestream/bonestream.toml:ro
      - bonestream-state:/state
    ports:
      - "127.0.0.1:7301:7301"
      - "127.0.0.1:7302:7302"
      - "127.0.0.1:7303:7303"
      - "127.0.0.1:7310:7310/udp"
volumes:
  bonestream-state:
