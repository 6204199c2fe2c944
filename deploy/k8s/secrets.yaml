# Placeholders: fill them before `kubectl apply` (an empty token is refused by the learner,
# an empty certificate by TLS: nothing runs open by accident). For example:
#   kubectl -n fairgne create secret generic fairgne-token --from-file=token=./token \
#     --dry-run=client -o yaml | kubectl apply -f -
#   kubectl -n fairgne create secret generic fairgne-learner-tls --from-file=tls.crt \
#     --from-file=tls.key --from-file=ca.crt --dry-run=client -o yaml | kubectl apply -f -
#   (and fairgne-actor-tls alike, with the actors' client certificate)
apiVersion: v1
kind: Secret
metadata:
  name: fairgne-token
type: Opaque
stringData:
  token: ""
---
apiVersion: v1
kind: Secret
metadata:
  name: fairgne-learner-tls
type: Opaque
stringData:
  tls.crt: ""
  tls.key: ""
  ca.crt: ""
---
apiVersion: v1
kind: Secret
metadata:
  name: fairgne-actor-tls
type: Opaque
stringData:
  tls.crt: ""
  tls.key: ""
  ca.crt: ""
