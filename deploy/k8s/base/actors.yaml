# The actors: stateless processes that step the delayed envs with the learner's latest
# policy and stream records to it. `replicas` is the one knob for scale (the run's
# env, delay and batch sizes come from the learner); every pod's actor id derives from
# its host name and process id, so replicas never collide. An actor that cannot reach
# the learner (not started yet, rescheduled) retries until it answers.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: delayrl-actor
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: delayrl
      delayrl.dev/role: actor
  # Actors are interchangeable: replace a quarter at a time, adding new ones first.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 25%
  template:
    metadata:
      labels:
        app.kubernetes.io/name: delayrl
        app.kubernetes.io/component: actor
        # The learner's NetworkPolicy admits gRPC from pods with this label.
        delayrl.dev/role: actor
    spec:
      automountServiceAccountToken: false
      # An actor stops between env steps; nothing to save.
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: actor
          image: delayrl:0.1.0
          imagePullPolicy: IfNotPresent
          command: [delayrl-actor]
          args:
            - --learner
            - grpcs://delayrl-learner:50051
            - --token-file
            - /etc/delayrl/token/token
            - --tls-ca
            - /etc/delayrl/tls/ca.crt
            # A Deployment restarts a container that exits: once the run is over the
            # actor idles (its report printed) until it is scaled down or deleted.
            - --after-finish
            - wait
          # One env loop per actor: one core; its policy and a few episodes of
          # history fit in a few hundred MiB.
          resources:
            requests:
              cpu: "1"
              memory: 300Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: token
              mountPath: /etc/delayrl/token
              readOnly: true
            - name: tls
              mountPath: /etc/delayrl/tls
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: token
          secret:
            secretName: delayrl-token
            defaultMode: 0440
        # Only the CA from the learner's TLS Secret: actors never see its private key.
        - name: tls
          secret:
            secretName: delayrl-tls
            defaultMode: 0440
            items:
              - key: ca.crt
                path: ca.crt
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
