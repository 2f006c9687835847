# Actors on any node, over gRPC to the learner's Service. Scale them with
#   kubectl scale deployment/cpl-grpc-actor --replicas=N
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cpl-grpc-actor
  labels: {app.kubernetes.io/name: cpl-grpc-actor}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: cpl-grpc-actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cpl-grpc-actor}
    spec:
      securityContext:
        runAsUser: 10001
        runAsGroup: 10001
        runAsNonRoot: true
      # Spread over the nodes where there is room; never refuse to schedule.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: cpl-grpc-actor}
      containers:
        - name: actor
          image: cpl
          imagePullPolicy: IfNotPresent
          command:
            - cpl-actor
            - run
            - --learner=http://cpl-learner:50051
            - --token-file=/run/secrets/cpl/token
            - --envs=1
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: token, mountPath: /run/secrets/cpl, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: cpl-token}
