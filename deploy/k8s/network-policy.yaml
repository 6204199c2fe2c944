# Only the learner and the actors reach the coordinator; only remote actors reach the
# learner's stream (local actors use shared memory inside its pod).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: fairgne-coordinator-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: fairgne-dual-coordinator
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/component: learner
        - podSelector:
            matchLabels:
              app.kubernetes.io/component: actor
      ports:
        - port: 50051
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: fairgne-learner-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: fairgne-learner
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/component: actor
      ports:
        - port: 9300
