# Actors: stateless, scale with `kubectl -n cusgail scale deployment actor
# --replicas=N`. Each makes its training data in the pod (expert-data.sh)
# and takes its actor id from its pod name, so replicas need no numbering.
# They reach replay and the learner by gRPC through their Services.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: actor}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: actor}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 15
      initContainers:
        - name: expert-data
          image: cusgail
          imagePullPolicy: IfNotPresent
          command: [sh, /etc/cusgail/expert-data.sh]
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: config, mountPath: /etc/cusgail, readOnly: true}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      containers:
        - name: actor
          image: cusgail
          imagePullPolicy: IfNotPresent
          command:
            - sh
            - -c
            - >-
              exec cusgail-actor run --learner http://learner:50052 --replay http://replay:50051 --transport grpc
              --data /data/merge-expert.mcap --data /data/interchange-expert.mcap --sims 4 --history-frames 4
              --token-file /run/secrets/cusgail/token
              --actor-id $(( $(cksum < /etc/hostname | cut -d ' ' -f 1) % 16777216 ))
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: token, mountPath: /run/secrets/cusgail, readOnly: true}
          # Measured in local mode: 155 MB resident; one core steps its four
          # simulations and runs their policy inference.
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {memory: 512Mi}
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      volumes:
        - {name: data, emptyDir: {}}
        - name: config
          configMap: {name: cusgail-config}
        - name: token
          secret: {secretName: cusgail-token, defaultMode: 0440}
