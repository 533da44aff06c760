#!/bin/sh
# Certificates for a cell deployed with mutual TLS, and a Zenoh configuration per identity.
#
#   deploy/tls/make-certs.sh OUT [ROUTER-NAME ...]
#
# OUT gets a CA (ca.pem, ca.key: keep the key off the cell's hosts), then for each identity (router, gateway, sim,
# worker, aggregator, decider, recorder, monitor, operator, sensor) a key and a certificate whose common name is the
# identity (what the router's access control matches), and OUT/<identity>.json5: deploy/zenoh/tls-router.json5 or
# tls-client.json5 with the paths filled in. The router's certificate names the ROUTER-NAMEs (host names or IP
# addresses the services connect to; default localhost and 127.0.0.1). Copy OUT/ca.pem and an identity's three
# files to the host that runs it. Needs openssl.
set -eu
[ $# -ge 1 ] || { echo "usage: $0 OUT [ROUTER-NAME ...]" >&2; exit 2; }
out=$1
shift
[ $# -ge 1 ] || set -- localhost 127.0.0.1
here=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
out=$(cd "$out" && pwd)
san=""
for name in "$@"; do
    case $name in
        *[!0-9.]*) san="$san,DNS:$name" ;;
        *) san="$san,IP:$name" ;;
    esac
done
san=${san#,}
umask 077
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$out/ca.key" -out "$out/ca.pem" -days 3650 \
    -subj "/CN=cellguard cell CA" -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
for id in router gateway sim worker aggregator decider recorder monitor operator sensor; do
    if [ "$id" = router ]; then names=$san; else names="DNS:$id"; fi
    printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$names" > "$out/$id.ext"
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$out/$id.key" -out "$out/$id.csr" -subj "/CN=$id" 2>/dev/null
    openssl x509 -req -in "$out/$id.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial -days 825 -sha256 \
        -extfile "$out/$id.ext" -out "$out/$id.pem" 2>/dev/null
    rm -f "$out/$id.csr" "$out/$id.ext"
    if [ "$id" = router ]; then template=tls-router.json5; else template=tls-client.json5; fi
    sed -e "s|@CERTS@|$out|g" -e "s|@ID@|$id|g" "$here/zenoh/$template" > "$out/$id.json5"
done
rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem "$out"/*.json5
echo "certificates and Zenoh configurations in $out (router names: $*)"
