#!/usr/bin/env bash
# Make the user/password credentials of the secured layout (deploy/zenoh/router-secure.json5):
#
#   deploy/zenoh/make-passwords.sh OUTDIR
#
# Writes OUTDIR/users.txt, the router's dictionary (one `user:password` a line), and
# OUTDIR/ROLE.password for each identity, the file a service names in COMPVLA_ZENOH_PASSWORD_FILE
# (with COMPVLA_ZENOH_USER=ROLE), and OUTDIR/gateway.token, the REST bearer token of
# `compvla-gateway --token-file` (not a zenoh credential). Every secret is 24 random bytes,
# base64url. All files are mode 600: give each service's user read access to its own files only.
# Existing ROLE.password and gateway.token files are kept, so a rerun adds identities without
# changing the others' passwords.
#
# Environment:
#   COMPVLA_ZENOH_ROLES  identities (default: controller sim policy gateway recorder teleop monitor)
set -euo pipefail

[ $# -eq 1 ] && [[ $1 != -* ]] || {
    sed -n '2,/^set -euo/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//' >&2
    exit 2
}
out=$1
roles=${COMPVLA_ZENOH_ROLES:-controller sim policy gateway recorder teleop monitor}
umask 077
mkdir -p "$out"

random_password() {
    if command -v openssl >/dev/null; then
        openssl rand -base64 24 | tr '+/' '-_'
    else
        head -c 24 /dev/urandom | base64 | tr '+/' '-_'
    fi
}

: >"$out/users.txt.new"
for role in $roles; do
    [ -s "$out/$role.password" ] || random_password >"$out/$role.password"
    printf '%s:%s\n' "$role" "$(tr -d '\r\n' <"$out/$role.password")" >>"$out/users.txt.new"
done
mv "$out/users.txt.new" "$out/users.txt"
[ -s "$out/gateway.token" ] || random_password >"$out/gateway.token"
echo "router dictionary: $out/users.txt (install as /etc/compvla/zenoh/users.txt on the router host)"
echo "passwords: $(for r in $roles; do printf '%s ' "$out/$r.password"; done)"
echo "gateway REST token: $out/gateway.token"
