# The learner and two local actors in one pod: they share the pod's IPC namespace, a
# memory-backed /dev/shm (iceoryx2's segments) and /tmp/iceoryx2 (its service and node
# files), and one uid, as deploy/docker-compose.yml's `ipc: service:shm` does. The learner
# also serves the gRPC stream for the remote actors (mutual TLS + token).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: fairgne-learner
spec:
  serviceName: fairgne-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: fairgne-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fairgne-learner
        app.kubernetes.io/component: learner
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # Time to write the final checkpoint on SIGTERM.
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: fairgne
          command: [fairgne-learner]
          args:
            - --config=/etc/fairgne/config.toml
            - --run-dir=/var/lib/fairgne/runs/default
            - --coordinator=http://fairgne-dual-coordinator:50051
            - --metrics-addr=0.0.0.0:9101
            # A restarted pod continues from the last checkpoint on its volume.
            - --resume
            - --grpc-addr=0.0.0.0:9300
            - --grpc-tls-cert=/etc/fairgne/tls/tls.crt
            - --grpc-tls-key=/etc/fairgne/tls/tls.key
            - --grpc-tls-client-ca=/etc/fairgne/tls/ca.crt
            - --grpc-auth-token-file=/etc/fairgne/token/token
          ports:
            - name: stream
              containerPort: 9300
            - name: metrics
              containerPort: 9101
          readinessProbe:
            exec:
              command: [fairgne-healthcheck, http, "http://127.0.0.1:9101/metrics"]
            periodSeconds: 10
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
          volumeMounts: &shared-mounts
            - name: config
              mountPath: /etc/fairgne/config.toml
              subPath: config.toml
              readOnly: true
            - name: token
              mountPath: /etc/fairgne/token
              readOnly: true
            - name: learner-tls
              mountPath: /etc/fairgne/tls
              readOnly: true
            - name: runs
              mountPath: /var/lib/fairgne/runs
            - name: dev-shm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
        - name: actor-0
          image: fairgne
          command: [fairgne-actor]
          args: [--actor-id=0, --config=/etc/fairgne/config.toml,
                 --coordinator=http://fairgne-dual-coordinator:50051,
                 --auth-token-file=/etc/fairgne/token/token]
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
          volumeMounts: &actor-mounts
            - name: config
              mountPath: /etc/fairgne/config.toml
              subPath: config.toml
              readOnly: true
            - name: token
              mountPath: /etc/fairgne/token
              readOnly: true
            - name: dev-shm
              mountPath: /dev/shm
            - name: iceoryx2
              mountPath: /tmp/iceoryx2
        - name: actor-1
          image: fairgne
          command: [fairgne-actor]
          args: [--actor-id=1, --config=/etc/fairgne/config.toml,
                 --coordinator=http://fairgne-dual-coordinator:50051,
                 --auth-token-file=/etc/fairgne/token/token]
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
          volumeMounts: *actor-mounts
      volumes:
        - name: config
          configMap:
            name: fairgne-config
        - name: token
          secret:
            secretName: fairgne-token
        - name: learner-tls
          secret:
            secretName: fairgne-learner-tls
        - name: dev-shm
          emptyDir:
            medium: Memory
            sizeLimit: 512Mi
        - name: iceoryx2
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 10Gi
---
apiVersion: v1
kind: Service
metadata:
  name: fairgne-learner
spec:
  selector:
    app.kubernetes.io/name: fairgne-learner
  ports:
    - name: stream
      port: 9300
      targetPort: stream
    - name: metrics
      port: 9101
      targetPort: metrics
