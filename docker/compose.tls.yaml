# TLS on the proxy: HTTPS on CLARE_PROXY_TLS_PORT with the certificate and key in CLARE_TLS_DIR
# (tls.crt, the full chain, and tls.key), e.g. from Let's Encrypt or your CA:
#   docker compose -f docker/compose.yaml -f docker/compose.tls.yaml up -d --build
# Plain HTTP stays on CLARE_PROXY_PORT; remove that port mapping to serve HTTPS only.
services:
  proxy:
    ports:
      - "${CLARE_PROXY_TLS_PORT:-8443}:8443"
    volumes:
      - ./nginx-tls.conf:/etc/nginx/clare-tls/tls.conf:ro
      - ${CLARE_TLS_DIR:-./tls}:/etc/nginx/certs:ro
