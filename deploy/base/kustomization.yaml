# kustomize base of roadcalib. Render with `kubectl kustomize deploy/overlays/<dev|prod>`; apply
# with `kubectl apply -k`. Written for the kustomize in Debian 12's kubectl (1.20, kustomize
# v2.0.3) and newer ones alike (which is why the overlays use `bases` and `patchesStrategicMerge`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - deployment.yaml
  - service.yaml
  - pvc.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
  - cronjob.yaml
  - cronjob-prune.yaml

# PLACEHOLDERS, not secrets: nothing real is committed. Provide the real ones per environment,
# either out of band (`kubectl create secret tls roadcalib-tls --cert=... --key=...` and
# `kubectl create secret generic roadcalib-tokens --from-file=tokens=...`, after removing this
# generator from the build) or with an overlay generator `behavior: replace` whose files stay out of
# git. The name suffix (a hash of the content) rolls the pods when a secret changes.
secretGenerator:
  - name: roadcalib-tls
    type: kubernetes.io/tls
    literals:
      - tls.crt=PLACEHOLDER-NOT-A-CERTIFICATE
      - tls.key=PLACEHOLDER-NOT-A-KEY
  - name: roadcalib-tokens
    literals:
      - tokens=PLACEHOLDER-NO-TOKENS
