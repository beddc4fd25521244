# Replay: one pod with its checkpoints on a persistent volume. Its expert
# data is made in the pod by the deterministic data job (expert-data.sh),
# so no volume is shared between pods. Health is asked with the bearer
# token (`cusgail health`): Kubernetes' own gRPC probe cannot send one.
apiVersion: v1
kind: Service
metadata:
  name: replay
  labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: replay}
spec:
  selector: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: replay}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
  labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: replay}
spec:
  serviceName: replay
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: replay}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: replay}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      # The final checkpoint on SIGTERM takes up to 60 s.
      terminationGracePeriodSeconds: 70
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
        - name: replay
          image: cusgail
          imagePullPolicy: IfNotPresent
          args:
            - cusgail-replay
            - --config=/etc/cusgail/replay.toml
            - --listen=0.0.0.0:50051
            - --token-file=/run/secrets/cusgail/token
          ports:
            - {name: grpc, containerPort: 50051}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: checkpoints, mountPath: /data/replay}
            - {name: config, mountPath: /etc/cusgail, readOnly: true}
            - {name: token, mountPath: /run/secrets/cusgail, readOnly: true}
          # Measured in local mode: 4.1 GB resident with the two training
          # roads' expert table at 4 history frames; about half a core.
          resources:
            requests: {cpu: 500m, memory: 5Gi}
            limits: {memory: 6Gi}
          startupProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50051", --token-file=/run/secrets/cusgail/token]}
            periodSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50051", --token-file=/run/secrets/cusgail/token]}
            periodSeconds: 10
            timeoutSeconds: 6
          livenessProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50051", --token-file=/run/secrets/cusgail/token]}
            periodSeconds: 20
            timeoutSeconds: 6
            failureThreshold: 3
          securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
      volumes:
        - {name: data, emptyDir: {}}
        - name: config
          configMap: {name: cusgail-config}
        - name: token
          secret: {secretName: cusgail-token, defaultMode: 0440}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
