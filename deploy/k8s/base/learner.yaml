# The learner: one process that trains, serves gRPC to actors and clients, and writes
# the run directory (metrics, checkpoints) onto its own PersistentVolumeClaim.
#
# A StatefulSet of one, not a Deployment: its pod keeps its name (delayrl-learner-0)
# and its volume claim across reschedules, and the controller never runs a second copy
# beside the first (a Deployment's rolling update would, on the same volume). A pod
# rescheduled for any reason starts with `--auto-resume` and goes on from the latest
# checkpoint in the run directory; SIGTERM (a delete, a drain, a rollout) makes the
# learner finish its step and write a checkpoint before it exits.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: delayrl-learner
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  # The Service below (a ClusterIP one, not headless: actors dial its stable address,
  # and one replica needs no per-pod DNS names).
  serviceName: delayrl-learner
  selector:
    matchLabels:
      app.kubernetes.io/name: delayrl
      delayrl.dev/role: learner
  # The run directory outlives the StatefulSet: deleting or scaling it to 0 leaves the
  # claim (and the checkpoints) for the next one to resume from. Delete the PVC
  # (state-delayrl-learner-0) by hand to start over.
  persistentVolumeClaimRetentionPolicy:
    whenDeleted: Retain
    whenScaled: Retain
  template:
    metadata:
      labels:
        app.kubernetes.io/name: delayrl
        app.kubernetes.io/component: learner
        delayrl.dev/role: learner
      annotations:
        # For Prometheus setups that discover targets by annotation.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      # The learner talks to no Kubernetes API.
      automountServiceAccountToken: false
      # Room for the final checkpoint (with replay.bin) after SIGTERM; raise it with
      # a large replay.capacity.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The claim's files belong to group 10001, so the image's user can write them.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: delayrl:0.1.0
          imagePullPolicy: IfNotPresent
          command: [delayrl-learner]
          args:
            - serve
            - --config
            - /etc/delayrl/config/run.toml
            - --run-dir
            - /var/lib/delayrl/run
            - --auto-resume
            - --listen
            - 0.0.0.0:50051
            - --health-listen
            - 0.0.0.0:50052
            - --metrics
            - 0.0.0.0:9100
            - --no-shm
            - --no-progress
            - --keep-serving
            - --token-file
            - /etc/delayrl/token/token
            - --tls-cert
            - /etc/delayrl/tls/tls.crt
            - --tls-key
            - /etc/delayrl/tls/tls.key
          ports:
            - name: grpc
              containerPort: 50051
            - name: health
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          # All three probes ask the standard grpc.health.v1.Health service on the
          # plain-text health port (the kubelet's grpc probe speaks neither TLS nor
          # bearer tokens). It answers from the same gRPC runtime that serves the
          # actors, so a wedged gRPC server fails liveness; `GET /healthz` on the
          # metrics port would say "ok" from the metrics server alone, so it is left
          # to humans and monitoring.
          #
          # Startup: a resumed learner reads its checkpoint (replay.bin included)
          # before it listens; allow up to 10 minutes for that.
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 120
          # Ready: SERVING (the learner says NOT_SERVING as its gRPC server closes; a
          # terminating pod leaves the Service's endpoints at once anyway).
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 2
          # Alive: a restart costs a checkpoint reload, so only after a minute of
          # silence.
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          # One process: `cpu` is what its trainer and gRPC runtime use together
          # (learner_threads stays "auto", 1 on the CPU fast path). No CPU limit (it
          # would only throttle); a memory limit equal to the request, so the
          # scheduler's arithmetic holds. The replay buffer lives in memory: raise both
          # with replay.capacity or a larger env.
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            # The run directory is /var/lib/delayrl/run, a folder on the claim (not its
            # root, which may hold a file system's lost+found).
            - name: state
              mountPath: /var/lib/delayrl
            - name: config
              mountPath: /etc/delayrl/config
              readOnly: true
            - name: token
              mountPath: /etc/delayrl/token
              readOnly: true
            - name: tls
              mountPath: /etc/delayrl/tls
              readOnly: true
            # The root file system is read-only; scratch files go here.
            - name: tmp
              mountPath: /tmp
      volumes:
        # Generated by kustomize with a hash suffix: a changed run.toml rolls the
        # learner, which resumes with the new file (e.g. a larger total_steps).
        - name: config
          configMap:
            name: delayrl-config
        # Secrets the user makes (the README's Kubernetes section); nothing here holds key material.
        - name: token
          secret:
            secretName: delayrl-token
            defaultMode: 0440
        - name: tls
          secret:
            secretName: delayrl-tls
            defaultMode: 0440
            items:
              - key: tls.crt
                path: tls.crt
              - key: tls.key
                path: tls.key
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
  volumeClaimTemplates:
    - apiVersion: v1
      kind: PersistentVolumeClaim
      metadata:
        name: state
        labels:
          app.kubernetes.io/name: delayrl
          app.kubernetes.io/component: learner
      spec:
        # One writer; the cluster's default StorageClass (set storageClassName in an
        # overlay to pick another).
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 10Gi
---
# gRPC (TLS + bearer token) for actors and clients, and Prometheus metrics. Actors dial
# grpcs://delayrl-learner:50051, so the learner's certificate must name this Service
# (the README's Kubernetes section). The health port is not here: the kubelet probes the pod itself.
apiVersion: v1
kind: Service
metadata:
  name: delayrl-learner
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: learner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: delayrl
    delayrl.dev/role: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
