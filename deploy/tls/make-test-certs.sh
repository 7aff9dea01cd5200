#!/usr/bin/env bash
# A test CA and one certificate per EARLY role, for the mutual-TLS router and clients
# of deploy/. Not for production: the CA key sits beside the certificates.
#
#   deploy/tls/make-test-certs.sh OUT_DIR [ROUTER_ADDRESS ...]
#
# OUT_DIR gets ca.crt (every process trusts it), router.crt/.key (its names: localhost,
# 127.0.0.1 and each ROUTER_ADDRESS, an IP or a DNS name) and <role>.crt/.key for each
# role, whose common name early-<role> is what the router's access control matches.
set -euo pipefail
if [ "$#" -lt 1 ]; then
  echo "usage: $0 OUT_DIR [ROUTER_ADDRESS ...]" >&2
  exit 2
fi
command -v openssl >/dev/null || { echo "openssl is needed (Debian: apt-get install openssl)" >&2; exit 1; }
out=$1
shift
ROLES=(learner broker actor demonstrator station observer)
mkdir -p "$out"
cd "$out"
umask 077  # private keys for their owner only
days=30

# The CA: EC P-256 keys throughout (rustls, under zenoh's TLS, takes them).
openssl ecparam -name prime256v1 -genkey -noout -out ca.key
openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=early-test-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.crt 2>/dev/null

# sign NAME EXTENSIONS: NAME.key and NAME.crt with common name early-NAME.
sign() {
  local name=$1 extensions=$2
  openssl ecparam -name prime256v1 -genkey -noout -out "$name.key.sec1"
  openssl pkcs8 -topk8 -nocrypt -in "$name.key.sec1" -out "$name.key"
  rm "$name.key.sec1"
  openssl req -new -key "$name.key" -subj "/CN=early-$name" -out "$name.csr"
  printf '%s\n' "$extensions" >"$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days" -extfile "$name.ext" -out "$name.crt" 2>/dev/null
  rm "$name.csr" "$name.ext"
}

names="DNS:localhost,IP:127.0.0.1"
for address in "$@"; do
  if [[ $address =~ ^[0-9.]+$ || $address == *:* ]]; then
    names+=",IP:$address"
  else
    names+=",DNS:$address"
  fi
done
sign router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$names"
for role in "${ROLES[@]}"; do
  sign "$role" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:early-$role"
done
chmod 644 ca.crt ./*.crt
rm -f ca.srl
echo "made in $(pwd): ca.crt, router.crt/.key, ${ROLES[*]/%/.crt/.key}"
