# roadcalib-server: stateless replicas sharing one registry (the ReadWriteMany PVC).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roadcalib
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: roadcalib
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: roadcalib
        app.kubernetes.io/component: server
    spec:
      # Longer than the whole shutdown: preStop (5 s) + drain (ROADCALIB_DRAIN_SECONDS, 20 s)
      # + the server's watchdog (2 s); the kubelet sends SIGKILL only after this.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Makes the registry volume group-writable for 10001 on volume types that honour it
        # (many NFS provisioners do not: there, export the share owned by 10001).
        fsGroup: 10001
        # Without it the kubelet chowns the whole registry at every mount.
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: roadcalib
              app.kubernetes.io/component: server
      containers:
        - name: server
          image: roadcalib:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: ROADCALIB_LISTEN
              value: "0.0.0.0:50051"
            - name: ROADCALIB_REGISTRY
              value: /var/lib/roadcalib
            - name: ROADCALIB_DRAIN_SECONDS
              value: "20"
            - name: ROADCALIB_WORKER_THREADS
              value: "2"
            # Memory, in GiB: a calibration step holds about 2.2x its request while it runs or
            # waits in the queue, a large locate call up to 0.15 GiB (1 M pixels, the answer
            # included), a cached camera 0.035 GiB (RSS measured at 1080p; 0.13 at 4K). The limit
            # below must hold 0.2 + LOCATOR_CACHE_ENTRIES x 0.035 + (WORKER_THREADS +
            # MAX_QUEUED_STEPS) x 2.2 x MAX_MESSAGE_MB / 1024 + (WORKER_THREADS +
            # MAX_QUEUED_LARGE_LOCATES) x 0.15 with a tenth to spare: here 0.2 + 0.56 + 4 x 0.55
            # + 4 x 0.15 = 3.6 of 4 GiB. Raise them together. 256 MiB is a 16.7 M point scan.
            - name: ROADCALIB_MAX_MESSAGE_MB
              value: "256"
            - name: ROADCALIB_MAX_QUEUED_STEPS
              value: "2"
            - name: ROADCALIB_MAX_QUEUED_LARGE_LOCATES
              value: "2"
            - name: ROADCALIB_LOCATOR_CACHE_ENTRIES
              value: "16"
          # Probes through grpc.health.v1. On SIGTERM (after preStop) the listener closes at once,
          # so probes fail and readiness drops while the calls already running drain.
          # Native grpc probes need Kubernetes >= 1.24 (GA in 1.27). On an older cluster use the
          # CLI in the image instead, for each probe:
          #   exec:
          #     command: ["roadcalib", "health", "--server", "127.0.0.1:50051", "--timeout_s", "3"]
          # adding "--service", "roadcalib.v1.CalibrationService" for the readiness probe.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            # The service's own name: NOT_SERVING while the registry's volume is gone, when ""
            # (liveness) stays SERVING so that the replica is not restarted onto a bare mount.
            grpc:
              port: 50051
              service: roadcalib.v1.CalibrationService
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Lets the endpoint controllers take the pod out of the Service before SIGTERM stops
            # the listener (the drain then only finishes calls already running).
            preStop:
              exec:
                command: ["sleep", "5"]
          # Sized with the flags above (see their comment).
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: registry
              mountPath: /var/lib/roadcalib
            - name: tmp
              mountPath: /tmp
            # TLS and tokens: the server uses them once these env vars are set (with real Secrets):
            # ROADCALIB_TLS_CERT_FILE=/etc/roadcalib/tls/tls.crt,
            # ROADCALIB_TLS_KEY_FILE=/etc/roadcalib/tls/tls.key,
            # ROADCALIB_TOKENS_FILE=/etc/roadcalib/tokens/tokens. The base serves plaintext so that
            # the kubelet's gRPC probes (which do not speak TLS) work. With TLS, probe by exec
            # (the command above) and set ROADCALIB_TLS_CA_FILE to the CA that signed tls.crt
            # (cert-manager writes it as ca.crt), with 127.0.0.1 among the certificate's SANs (or
            # --server naming one of its hosts). With mTLS, ROADCALIB_TLS_CLIENT_CERT_FILE and
            # ROADCALIB_TLS_CLIENT_KEY_FILE give the probe a client certificate.
            - name: tls
              mountPath: /etc/roadcalib/tls
              readOnly: true
            # Mounted as a directory, not with subPath: the kubelet then replaces the file when
            # the Secret changes, and the server loads the new tokens within seconds of that (no
            # restart). A subPath mount never sees an update.
            - name: tokens
              mountPath: /etc/roadcalib/tokens
              readOnly: true
      volumes:
        - name: registry
          persistentVolumeClaim:
            claimName: roadcalib-registry
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: tls
          secret:
            secretName: roadcalib-tls
            defaultMode: 0440
        - name: tokens
          secret:
            secretName: roadcalib-tokens
            defaultMode: 0440
