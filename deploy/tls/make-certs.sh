#!/usr/bin/env bash
# Make the certificates of the mTLS layout (deploy/zenoh/router-mtls.json5) with openssl:
#
#   deploy/tls/make-certs.sh OUTDIR ROUTER_NAME [ROUTER_NAME ...]
#
#   OUTDIR       where the files go (created; private keys are mode 600)
#   ROUTER_NAME  the names and addresses clients use to reach the router (edge host), e.g.
#                edge.lab.example 10.0.0.2; they go into the router certificate's subjectAltName,
#                and the first one into the clients' connect endpoint.
#
# Writes ca.pem (+ ca-key.pem: keep it off the robots' hosts), router.pem/router-key.pem, and per
# identity ROLE.pem/ROLE-key.pem (common name = ROLE, the ACL subject) with ROLE.json5, the client
# config for that identity (from deploy/zenoh/client-mtls.json5). An existing CA in OUTDIR is
# reused, so a rerun adds or renews certificates without touching the other hosts' trust.
#
# Environment:
#   COMPVLA_TLS_ROLES  identities (default: controller sim policy gateway recorder teleop monitor)
#   COMPVLA_TLS_DIR    the directory the files will have on the hosts (default: OUTDIR, absolute);
#                      written into the client configs
#   COMPVLA_TLS_PORT   the router's port (default 7447)
#   COMPVLA_TLS_DAYS   validity of the certificates in days (default 825)
set -euo pipefail

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//' >&2
    exit 2
}
[ $# -ge 2 ] || usage
case "$1" in -h | --help) usage ;; esac
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }

out=$1
shift
here=$(cd "$(dirname "$0")" && pwd)
template="$here/../zenoh/client-mtls.json5"
roles=${COMPVLA_TLS_ROLES:-controller sim policy gateway recorder teleop monitor}
port=${COMPVLA_TLS_PORT:-7447}
days=${COMPVLA_TLS_DAYS:-825}

mkdir -p "$out"
out=$(cd "$out" && pwd)
tls_dir=${COMPVLA_TLS_DIR:-$out}
umask 077
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

new_key() { # P-256 keys in PKCS#8, which rustls (zenoh's TLS) reads
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1"
}

# sign NAME CN EXTENSIONS: NAME.pem and NAME-key.pem, signed by the CA
sign() {
    local name=$1 cn=$2 ext=$3
    new_key "$out/$name-key.pem"
    openssl req -new -key "$out/$name-key.pem" -subj "/CN=$cn" -out "$work/$name.csr"
    printf '%s\n' "$ext" >"$work/$name.ext"
    openssl x509 -req -in "$work/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
        -CAserial "$work/ca.srl" -sha256 -days "$days" -extfile "$work/$name.ext" -out "$out/$name.pem" 2>/dev/null
    chmod 644 "$out/$name.pem"
}

if [ ! -f "$out/ca.pem" ]; then
    new_key "$out/ca-key.pem"
    openssl req -x509 -new -key "$out/ca-key.pem" -sha256 -days "$((days + 365))" -subj "/CN=compvla-ca" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out "$out/ca.pem"
    chmod 644 "$out/ca.pem"
    echo "new CA: $out/ca.pem"
fi

san=""
for name in "$@"; do
    if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+="IP:$name,"; else san+="DNS:$name,"; fi
done
sign router "$1" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=${san%,}"
echo "router: $out/router.pem for ${san%,}"

host=$1
[[ $host == *:* ]] && host="[$host]" # an IPv6 address in an endpoint
for role in $roles; do
    sign "$role" "$role" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
    {
        echo "// The client config of identity $role (deploy/tls/make-certs.sh from deploy/zenoh/client-mtls.json5)."
        sed -e '/^\/\//d' -e "s|/etc/compvla/tls|$tls_dir|g" -e "s|ROLE|$role|g" \
            -e "s|EDGE_HOST:7447|$host:$port|g" "$template"
    } >"$out/$role.json5"
    chmod 644 "$out/$role.json5"
    echo "$role: $out/$role.pem, $out/$role.json5"
done
