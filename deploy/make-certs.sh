#!/usr/bin/env bash
# Make a private CA and per-host certificates for crystalbox's mutual-TLS bus.
#
#   deploy/make-certs.sh OUT_DIR [NAME:CN[:SAN,SAN...]] ...
#
# Without NAME arguments it makes the three certificates of the default access-control
# rules: router (CN crystalbox-router), coordinator (CN crystalbox-coordinator) and
# worker (CN crystalbox-worker), each with SANs for localhost, 127.0.0.1 and the
# multi-host test's addresses 10.77.0.1-10.77.0.3. Every certificate is valid for TLS
# server and client use: the coordinator's host may run the router and local workers with
# one certificate. The CA's private key stays in OUT_DIR/ca.key: keep it off the workers.
#
#   deploy/make-certs.sh certs                                  # the defaults
#   deploy/make-certs.sh certs router:crystalbox-router:DNS:head,IP:192.0.2.10 \
#                              worker-node7:crystalbox-worker:DNS:node7
#
# Environment: DAYS (validity, default 825), CA_CN (default "crystalbox bus CA").
set -euo pipefail

if [ $# -lt 1 ]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
out=$1
shift
days=${DAYS:-825}
ca_cn=${CA_CN:-crystalbox bus CA}
default_sans="DNS:localhost,IP:127.0.0.1,IP:10.77.0.1,IP:10.77.0.2,IP:10.77.0.3"
if [ $# -eq 0 ]; then
    set -- "router:crystalbox-router" "coordinator:crystalbox-coordinator" "worker:crystalbox-worker"
fi

mkdir -p "$out"
umask 077
if [ ! -f "$out/ca.key" ]; then
    openssl req -x509 -new -nodes -newkey rsa:3072 -sha256 -days "$days" \
        -keyout "$out/ca.key" -out "$out/ca.pem" -subj "/CN=$ca_cn" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

for spec in "$@"; do
    IFS=: read -r name cn sans <<<"$spec"
    # "name:cn:DNS:a,IP:b" splits the SAN list at its own colons: take everything after name:cn:
    sans=${spec#"$name:$cn"}
    sans=${sans#:}
    [ -n "$sans" ] || sans=$default_sans
    if [ -z "$name" ] || [ -z "$cn" ]; then
        echo "make-certs.sh: expected NAME:CN[:SANS], got '$spec'" >&2
        exit 2
    fi
    extensions=$(mktemp)
    trap 'rm -f "$extensions"' EXIT
    cat >"$extensions" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
EXT
    openssl req -new -nodes -newkey rsa:2048 -sha256 -keyout "$out/$name.key" -out "$out/$name.csr" \
        -subj "/CN=$cn" 2>/dev/null
    openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
        -days "$days" -sha256 -extfile "$extensions" -out "$out/$name.pem" 2>/dev/null
    rm -f "$out/$name.csr" "$extensions"
    echo "$out/$name.pem  CN=$cn  SAN=$sans"
done
chmod 644 "$out"/*.pem
