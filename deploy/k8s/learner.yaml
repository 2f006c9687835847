# The learner: one pod, its run folder on a volume claim, and the
# shared-memory actors beside it as extra containers. They share /dev/shm
# and iceoryx2's folder through memory-backed emptyDirs; iceoryx2 tells a
# dead actor by its file lock there, which works across the containers'
# PID namespaces.
apiVersion: v1
kind: Service
metadata:
  name: cpl-learner
  labels: {app.kubernetes.io/name: cpl-learner}
spec:
  selector: {app.kubernetes.io/name: cpl-learner}
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
---
# The StatefulSet's governing service (stable DNS for its one pod).
apiVersion: v1
kind: Service
metadata:
  name: cpl-learner-pods
  labels: {app.kubernetes.io/name: cpl-learner}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: cpl-learner}
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: cpl-learner
  labels: {app.kubernetes.io/name: cpl-learner}
spec:
  serviceName: cpl-learner-pods
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: cpl-learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cpl-learner}
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        runAsNonRoot: true
      # Room for the final checkpoint after SIGTERM.
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: cpl
          imagePullPolicy: IfNotPresent
          command:
            - cpl-learner
            - serve
            - --config=/etc/cpl/config.toml
            - --out=/var/lib/cpl/run
            - --resume
            - --grpc=0.0.0.0:50051
            - --shm=cpl
            - --token-file=/run/secrets/cpl/token
          ports:
            - name: grpc
              containerPort: 50051
          # Resuming replays the log before serving: give it time.
          startupProbe:
            grpc: {port: 50051}
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc: {port: 50051}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - {name: run, mountPath: /var/lib/cpl}
            - {name: shm, mountPath: /dev/shm}
            - {name: iceoryx2, mountPath: /tmp/iceoryx2}
            - {name: config, mountPath: /etc/cpl, readOnly: true}
            - {name: token, mountPath: /run/secrets/cpl, readOnly: true}
        - name: shm-actor-0
          image: cpl
          imagePullPolicy: IfNotPresent
          command: [cpl-actor, run, --shm=cpl, --envs=1]
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: shm, mountPath: /dev/shm}
            - {name: iceoryx2, mountPath: /tmp/iceoryx2}
        - name: shm-actor-1
          image: cpl
          imagePullPolicy: IfNotPresent
          command: [cpl-actor, run, --shm=cpl, --envs=1]
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: shm, mountPath: /dev/shm}
            - {name: iceoryx2, mountPath: /tmp/iceoryx2}
      volumes:
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 512Mi}
        - name: iceoryx2
          emptyDir: {medium: Memory, sizeLimit: 16Mi}
        - name: config
          configMap: {name: cpl-config}
        - name: token
          secret: {secretName: cpl-token}
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 10Gi}
