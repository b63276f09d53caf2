#!/usr/bin/env sh
# Make the secrets of a MOPP deployment in compose/secrets/ (mounted on /etc/mopp/zenoh):
#   ca.pem ca.key            a private certificate authority (keep ca.key offline once done)
#   router.pem router.key    the router's TLS certificate, valid for the names given as arguments
#   usrpwd.txt               one random password per MOPP user, read by the router
#   router.json5 client-*.json5   the configs of compose/zenoh/ with those passwords filled in
# Usage: compose/make-secrets.sh [DNS-NAME-OR-IP ...]   (default: router localhost 127.0.0.1)
# Run it again to rotate everything (restart the stack afterwards).
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out="$here/secrets"
mkdir -p "$out"
chmod 700 "$out"
[ "$#" -gt 0 ] || set -- router localhost 127.0.0.1

san=""
for name in "$@"; do
  case "$name" in
    *[!0-9.]*) entry="DNS:$name" ;;
    *) entry="IP:$name" ;;
  esac
  san="${san:+$san,}$entry"
done

openssl req -x509 -newkey rsa:3072 -nodes -days 825 -subj "/CN=MOPP deployment CA" \
  -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:3072 -nodes -subj "/CN=$1" -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth\n' "$san" > "$out/router.ext"
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
  -days 825 -extfile "$out/router.ext" -out "$out/router.pem" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"

cp "$here/zenoh/router.json5" "$out/router.json5"
: > "$out/usrpwd.txt"
for file in "$here"/zenoh/client-*.json5; do
  user=$(sed -n 's/.*user: "\([^"]*\)".*/\1/p' "$file")
  password=$(openssl rand -hex 24)
  printf '%s:%s\n' "$user" "$password" >> "$out/usrpwd.txt"
  sed "s/CHANGE-ME-$user/$password/" "$file" > "$out/$(basename "$file")"
done
# The containers run as uid 10001; only it (and root) may read the secrets.
chmod 600 "$out"/*
echo "secrets written to $out for: $*"
echo "then: sudo chown -R 10001:10001 $out  (the containers run as uid 10001)"
echo "copy $out to every machine that runs a MOPP container (see README.md)"
