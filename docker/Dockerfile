# bonestream service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t bonestream .
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY service ./service
COPY replay_tools ./replay_tools
RUN pip install --no-cache-dir .
# Inside a container the service must listen on all interfaces to be reachable; the
# compose file publishes only the ports it needs.
EXPOSE 7301 7302 7303 7310/udp
VOLUME ["/state"]
ENTRYPOINT ["bonestream"]
CMD ["serve", "--config", "/etc/bonestream/bonestream.toml", "--state-dir", "/state"]
