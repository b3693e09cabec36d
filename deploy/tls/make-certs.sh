#!/bin/sh
# Makes the TLS material of a uwbquad deployment with OpenSSL: a private CA, the router's certificate
# and one client certificate per machine, all X.509 v3 with the extensions zenoh (rustls) requires.
#
#   deploy/tls/make-certs.sh OUT_DIR ROUTER_NAME_OR_IP [MACHINE ...]
#
# e.g. deploy/tls/make-certs.sh /etc/uwbquad/tls 192.168.1.10 onboard anchors ground
# Each machine's common name (CN) is the machine's name: deploy/router-tls.json5's access control
# keys on it. Keys are written 0600; keep ca.key off the vehicle. An existing CA in OUT_DIR is reused,
# so machines can be added later.
set -eu
if [ $# -lt 2 ]; then
    echo "usage: $0 OUT_DIR ROUTER_NAME_OR_IP [MACHINE ...]" >&2
    exit 2
fi
out=$1 router=$2
shift 2
days=825
mkdir -p "$out"
umask 077
cd "$out"

case $router in
    *[!0-9.]*) router_san="DNS:$router" ;;  # a host name
    *) router_san="IP:$router" ;;
esac

if [ ! -f ca.key ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
        -subj "/CN=uwbquad-ca" -keyout ca.key -out ca.crt \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" 2>/dev/null
fi

# sign NAME SAN EKU: NAME.key and NAME.crt, CN = NAME
sign() {
    printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature,keyEncipherment" \
        "extendedKeyUsage=$3" "subjectAltName=$2" "authorityKeyIdentifier=keyid" > "$1.ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
        -keyout "$1.key" -out "$1.csr" 2>/dev/null
    openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -days "$days" \
        -extfile "$1.ext" -out "$1.crt" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
    chmod 600 "$1.key"
    chmod 644 "$1.crt"
}

# The router both serves (its clients check the name they dial) and is a client of none.
sign router "$router_san" serverAuth,clientAuth
for machine in "$@"; do
    case $machine in
        router|ca|*[!A-Za-z0-9_-]*) echo "$0: machine name '$machine' must be letters, digits, '_' or '-' and not router or ca" >&2; exit 2 ;;
    esac
    sign "$machine" "DNS:$machine" clientAuth
done
chmod 644 ca.crt
echo "wrote $(pwd): ca.crt ca.key router.crt router.key${*:+ $(printf '%s.crt/.key ' "$@")}"
