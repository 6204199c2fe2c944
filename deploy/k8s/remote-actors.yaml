# Actors that reach the learner over the network (gRPC, mutual TLS, the bearer token), as
# actors on other nodes do; scale with `kubectl -n fairgne scale deploy/fairgne-remote-actor`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fairgne-remote-actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: fairgne-remote-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fairgne-remote-actor
        app.kubernetes.io/component: actor
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: actor
          image: fairgne
          # Every replica runs this one command: its actor id is the CRC of its pod name
          # (unique per pod; far from the local actors' 0 and 1).
          command: [bash, -c]
          args:
            - >-
              exec fairgne-actor
              --actor-id="$(printf %s "$HOSTNAME" | cksum | cut -d' ' -f1)"
              --config=/etc/fairgne/config.toml
              --coordinator=http://fairgne-dual-coordinator:50051
              --auth-token-file=/etc/fairgne/token/token
              --transport=grpc
              --learner=https://fairgne-learner:9300
              --tls-ca=/etc/fairgne/tls/ca.crt
              --tls-cert=/etc/fairgne/tls/tls.crt
              --tls-key=/etc/fairgne/tls/tls.key
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
          volumeMounts:
            - name: config
              mountPath: /etc/fairgne/config.toml
              subPath: config.toml
              readOnly: true
            - name: token
              mountPath: /etc/fairgne/token
              readOnly: true
            - name: actor-tls
              mountPath: /etc/fairgne/tls
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: fairgne-config
        - name: token
          secret:
            secretName: fairgne-token
        - name: actor-tls
          secret:
            secretName: fairgne-actor-tls
