#!/usr/bin/env bash
# Test certificates for the secure bus (TLS with client certificates + access control).
#
#   deploy/secure/make-test-certs.sh OUT_DIR [CLIENT_CN ...]
#
# Writes into OUT_DIR (created, mode 700):
#   ca.pem ca.key                 a throw-away certificate authority (10 days)
#   router.pem router.key         the router: CN=router, SAN localhost, 127.0.0.1, $ROUTER_SANS
#   <cn>.pem <cn>.key             one client identity per CN (default: every bus service,
#                                 "operator" for people's tools, and "intruder", a valid
#                                 certificate that no access-control policy names)
# ROUTER_SANS adds subject alternative names, e.g. ROUTER_SANS="DNS:router,IP:169.254.77.1".
# FOR TESTS AND LAB TRIALS ONLY: a real lab signs with its own CA. Private keys are never
# committed: write them outside the work tree.
set -euo pipefail

out=${1:?usage: make-test-certs.sh OUT_DIR [CLIENT_CN ...]}
shift
clients=("$@")
if [ ${#clients[@]} -eq 0 ]; then
  clients=(robot-driver haptics-driver pose-bridge hand-retarget
           arm-control recorder policy-runner view monitor operator intruder)
fi
days=${CERT_DAYS:-10}
mkdir -p "$out"
chmod 700 "$out"
cd "$out"

# Elliptic-curve keys (P-256): small, fast, and accepted by rustls (Zenoh's TLS).
newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; chmod 600 "$1"; }

newkey ca.key
openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/O=bunny-teleop test/CN=bunny test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem

# sign NAME EXTENSIONS...: NAME.key + NAME.pem signed by the CA
sign() {
  local name=$1 ext=$2
  newkey "$name.key"
  openssl req -new -key "$name.key" -subj "/O=bunny-teleop test/CN=$name" -out "$name.csr"
  printf '%b' "$ext" > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days" -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
}

sans="DNS:localhost,IP:127.0.0.1${ROUTER_SANS:+,$ROUTER_SANS}"
sign router "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=$sans\n"
for cn in "${clients[@]}"; do
  case $cn in *[!A-Za-z0-9._-]*|'') echo "bad client name: $cn" >&2; exit 2 ;; esac
  sign "$cn" "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\n"
done
rm -f ca.srl
echo "certificates in $out: ca router ${clients[*]}"
