# Weekly retention (`roadcalib prune`): every site's artifacts keep their 10 newest intact versions
# (and what those were derived from, and the pixel tables they name); deleted sites leave the
# registry's trash 30 days after DeleteSite. Nightly recalibration adds a version of each artifact
# a night, so without it the registry volume grows by megabytes a site a night. Needs the admin
# scope when the server has --tokens_file. The job fails when any site failed (named in its log);
# the others are pruned.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: roadcalib-prune
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: prune
spec:
  suspend: false
  schedule: "15 5 * * 0"
  concurrencyPolicy: Forbid
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 5
  jobTemplate:
    spec:
      backoffLimit: 1
      activeDeadlineSeconds: 7200
      template:
        metadata:
          labels:
            app.kubernetes.io/name: roadcalib
            app.kubernetes.io/component: prune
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
            - name: prune
              image: roadcalib:0.1.0
              imagePullPolicy: IfNotPresent
              command:
                - roadcalib
                - prune
                - --server
                - roadcalib:50051
                - --keep_versions
                - "10"
                - --trash_min_age_days
                - "30"
              env:
                # With the server's --tokens_file: a token of the admin scope
                # (`kubectl create secret generic roadcalib-prune-token --from-file=token`).
                # Absent (optional), the job calls without one, as a server without tokens expects.
                - name: ROADCALIB_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: roadcalib-prune-token
                      key: token
                      optional: true
              resources:
                requests:
                  cpu: 50m
                  memory: 64Mi
                limits:
                  cpu: 500m
                  memory: 256Mi
              securityContext:
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities:
                  drop: ["ALL"]
