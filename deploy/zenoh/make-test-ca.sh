#!/bin/sh
# Make a TEST certificate authority and certificates for the mTLS configs (*-tls.json5).
#
#   ./make-test-ca.sh [OUT_DIR] [ROUTER_HOST...]
#
# OUT_DIR defaults to ./certs. The router certificate is valid for localhost, 127.0.0.1 and any
# extra host names / IP addresses given. Clients get one certificate each, whose common name is
# the ACL subject: robot, operator, viewer. Keys are EC P-256, unencrypted, mode 0600.
# For a real deployment use your organisation's CA, keep ca.key offline, and give every robot
# and every operator its own certificate.
set -eu
OUT=${1:-certs}
[ $# -gt 0 ] && shift
DAYS=${DAYS:-365}
mkdir -p "$OUT"
cd "$OUT"
umask 077

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# the CA
newkey ca.key
openssl req -x509 -new -key ca.key -sha256 -days "$DAYS" -subj "/CN=p3dx-rt test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out ca.crt

sign() {  # name, extension-file
    openssl req -new -key "$1.key" -subj "/CN=$1" -out "$1.csr"
    openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -sha256 -days "$DAYS" \
        -extfile "$2" -out "$1.crt" 2>/dev/null
    rm -f "$1.csr" "$2"
}

# the router (server + client use: routers may connect to each other)
SAN="DNS:localhost,IP:127.0.0.1"
for h in "$@"; do
    case "$h" in
        *[!0-9.]*) SAN="$SAN,DNS:$h" ;;
        *) SAN="$SAN,IP:$h" ;;
    esac
done
newkey router.key
printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n' "$SAN" > router.ext
sign router router.ext

# the clients; their CN is what the router's ACL matches
for who in robot operator viewer; do
    newkey "$who.key"
    printf 'extendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\nsubjectAltName=DNS:%s\n' "$who" > "$who.ext"
    sign "$who" "$who.ext"
done
rm -f ca.srl
chmod 0644 ./*.crt
echo "test CA and certificates written to $(pwd)"
