# The learner: one pod, its checkpoints, TensorBoard logs and weights on a
# persistent volume; it starts the experiment of cusgail-config itself and
# resumes it from its newest checkpoint whenever the pod (re)starts. Its
# validation and test data are made in the pod (expert-data.sh). For a GPU:
# `kubectl apply -k deploy/k8s/gpu`.
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: learner}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: learner}
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cusgail, app.kubernetes.io/component: learner}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      # The iteration in flight and a checkpoint on SIGTERM: up to 60 s.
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
        - name: learner
          image: cusgail-learner
          imagePullPolicy: IfNotPresent
          args:
            - cusgail-learner
            - serve
            - --replay=http://replay:50051
            - --listen=0.0.0.0:50052
            - --token-file=/run/secrets/cusgail/token
            - --out=/data/experiments
            - --experiment=/etc/cusgail/experiment.toml
          ports:
            - {name: grpc, containerPort: 50052}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: experiments, mountPath: /data/experiments}
            - {name: config, mountPath: /etc/cusgail, readOnly: true}
            - {name: token, mountPath: /run/secrets/cusgail, readOnly: true}
          # Measured in local mode: 0.5 GB resident on the CPU, one core busy
          # per libtorch thread of the default experiment.
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          startupProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50052", --token-file=/run/secrets/cusgail/token]}
            periodSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50052", --token-file=/run/secrets/cusgail/token]}
            periodSeconds: 10
            timeoutSeconds: 6
          livenessProbe:
            exec: {command: [cusgail, health, "http://127.0.0.1:50052", --token-file=/run/secrets/cusgail/token]}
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
        name: experiments
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
