# A stand-in for the `nginx` image docker/compose.yaml names, built from Debian's own package
# (nginx 1.22 in bookworm) where no image can be pulled: it reads /etc/nginx/nginx.conf and runs
# in the foreground, as the official image. docker/test.sh builds it.
FROM debian:bookworm-slim
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nginx-light \
    && rm -rf /var/lib/apt/lists/*
EXPOSE 80 443
# SIGQUIT: finish the open requests, then exit (as the official image).
STOPSIGNAL SIGQUIT
CMD ["nginx", "-g", "daemon off;"]
