#!/usr/bin/env bash
# Make a private CA and one certificate per DUCF role, for the secure profile (mutual TLS + ACL).
#
#   deploy/make_certs.sh [OUT_DIR] [INTERSECTION ...]
#
#   OUT_DIR        where to write (default deploy/certs/, which git ignores); created if missing
#   INTERSECTION   intersection ids (default: A B C D, the docker-compose ones)
#
# Writes, into OUT_DIR:
#   ca.pem, ca.key                 the CA (keep ca.key private: it signs new identities)
#   router.pem, router.key         the Zenoh router; CN=router, SAN DNS:router, DNS:zenohd,
#                                  DNS:localhost, IP:127.0.0.1 (clients verify it by name)
#   aggregator.pem/.key            CN=aggregator
#   trainer-X.pem/.key             CN=trainer-X   for each intersection X
#   vehicle-X.pem/.key             CN=vehicle-X   for each intersection X
#   monitor.pem/.key               CN=monitor     (read-only: `ducf status`, dashboards)
#
# The router's access_control (deploy/secure_profile.py, deploy/zenohd-secure.json5) grants rights
# by the certificate's common name, so the CN *is* the identity: give each process only its own
# key. Keys are RSA 2048 in PKCS#8 PEM, mode 0600 in a 0700 directory; certificates carry
# serverAuth+clientAuth so that any node may also listen (a peer, a second router meshing).
# Mount OUT_DIR read-only at /certs in the containers (deploy/docker-compose.secure.yml).
# Environment: DAYS (validity, default 825), KEY_BITS (default 2048), FORCE=1 to overwrite a CA.
set -euo pipefail

command -v openssl >/dev/null || { echo "make_certs.sh: openssl is required" >&2; exit 2; }

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-"$here/certs"}
shift || true
intersections=("$@")
[ ${#intersections[@]} -gt 0 ] || intersections=(A B C D)
days=${DAYS:-825}
bits=${KEY_BITS:-2048}

for x in "${intersections[@]}"; do
    [[ "$x" =~ ^[A-Za-z0-9_-]+$ ]] || { echo "make_certs.sh: bad intersection id '$x'" >&2; exit 2; }
done

umask 077
mkdir -p "$out"
chmod 700 "$out"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

# --- the CA (kept when it exists, so adding an intersection does not invalidate issued certs)
if [ ! -f "$out/ca.pem" ] || [ "${FORCE:-0}" = 1 ]; then
    openssl genpkey -algorithm RSA -pkeyopt "rsa_keygen_bits:$bits" -out "$out/ca.key" 2>/dev/null
    openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/O=DUCF/CN=ducf-ca" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$out/ca.pem"
fi

# issue NAME SAN: a key and a CA-signed leaf certificate with CN=NAME
issue() {
    local name=$1 san=$2
    openssl genpkey -algorithm RSA -pkeyopt "rsa_keygen_bits:$bits" -out "$out/$name.key" 2>/dev/null
    openssl req -new -key "$out/$name.key" -subj "/O=DUCF/CN=$name" -out "$tmp/$name.csr"
    cat >"$tmp/$name.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
subjectAltName=$san
EOF
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -days "$days" -sha256 -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
    openssl verify -CAfile "$out/ca.pem" "$out/$name.pem" >/dev/null
}

issue router "DNS:router,DNS:zenohd,DNS:localhost,IP:127.0.0.1"
issue aggregator "DNS:aggregator"
issue monitor "DNS:monitor"
for x in "${intersections[@]}"; do
    issue "trainer-$x" "DNS:trainer-$x"
    issue "vehicle-$x" "DNS:vehicle-$x"
done
chmod 600 "$out"/*.key
chmod 644 "$out"/*.pem
echo "make_certs.sh: wrote CA and certificates for router, aggregator, monitor and intersections ${intersections[*]} to $out"
