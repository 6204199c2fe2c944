apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: fairgne-coordinator-state
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fairgne-dual-coordinator
spec:
  replicas: 1
  # One writer of the state volume at a time.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: fairgne-dual-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fairgne-dual-coordinator
        app.kubernetes.io/component: coordinator
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: dual-coordinator
          image: fairgne
          command:
            - fairgne-coordinator-from-config
            - /etc/fairgne/config.toml
            - --listen=0.0.0.0:50051
            - --state-dir=/var/lib/fairgne/coordinator
            - --metrics-addr=0.0.0.0:9100
            - --auth-token-file=/etc/fairgne/token/token
            # Plaintext inside the cluster, reachable by the learner and the actors only
            # (network-policy.yaml); give it --tls-cert/--tls-key (and the clients
            # --coordinator-tls-ca) to encrypt it too.
            - --insecure
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
          readinessProbe:
            exec:
              command: [fairgne-healthcheck, grpc, "127.0.0.1:50051", fairgne.v1.DualCoordinator]
            periodSeconds: 5
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
          volumeMounts:
            - name: config
              mountPath: /etc/fairgne/config.toml
              subPath: config.toml
              readOnly: true
            - name: token
              mountPath: /etc/fairgne/token
              readOnly: true
            - name: state
              mountPath: /var/lib/fairgne/coordinator
      volumes:
        - name: config
          configMap:
            name: fairgne-config
        - name: token
          secret:
            secretName: fairgne-token
        - name: state
          persistentVolumeClaim:
            claimName: fairgne-coordinator-state
---
apiVersion: v1
kind: Service
metadata:
  name: fairgne-dual-coordinator
spec:
  selector:
    app.kubernetes.io/name: fairgne-dual-coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
