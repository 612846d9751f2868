# Nightly recalibration of every site listed in /bundles/list.txt through the service
# (`roadcalib batch`). It is resumable: a site already calibrated from the same inputs is
# skipped. The job fails (non-zero exit) when any site failed; the log holds the table with the
# reason per site, /tmp/batch-report.json the JSON report.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: roadcalib-batch
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: batch
spec:
  suspend: false
  schedule: "30 2 * * *"
  concurrencyPolicy: Forbid
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 5
  jobTemplate:
    spec:
      backoffLimit: 1
      activeDeadlineSeconds: 21600
      template:
        metadata:
          labels:
            app.kubernetes.io/name: roadcalib
            app.kubernetes.io/component: batch
        spec:
          restartPolicy: Never
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            seccompProfile:
              type: RuntimeDefault
          containers:
            - name: batch
              image: roadcalib:0.1.0
              imagePullPolicy: IfNotPresent
              command:
                - roadcalib
                - batch
                - --server
                - roadcalib:50051
                - --bundles
                - /bundles/list.txt
                - --parallel
                - "2"
                - --report
                - /tmp/batch-report.json
              env:
                # With the server's --tokens_file: a token of the calibrate and query scopes
                # (`kubectl create secret generic roadcalib-batch-token --from-file=token`). Absent
                # (optional), the job calls without one, as a server without tokens expects. For
                # TLS, set ROADCALIB_TLS_CA_FILE to a mounted CA and --server to a name its
                # certificate carries.
                - name: ROADCALIB_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: roadcalib-batch-token
                      key: token
                      optional: true
              resources:
                requests:
                  cpu: 100m
                  memory: 256Mi
                limits:
                  cpu: "1"
                  memory: 2Gi
              securityContext:
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities:
                  drop: ["ALL"]
              volumeMounts:
                - name: bundles
                  mountPath: /bundles
                  readOnly: true
                - name: tmp
                  mountPath: /tmp
          volumes:
            - name: bundles
              persistentVolumeClaim:
                claimName: roadcalib-bundles
                readOnly: true
            - name: tmp
              emptyDir:
                sizeLimit: 256Mi
