# The shared token of coordinator and workers. Do not commit a real one; create it with
#   kubectl -n driving create secret generic coordinator-token \
#     --from-literal=COORDINATOR_TOKEN="$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')"
# or edit this file (not part of kustomization.yaml) and kubectl apply -f it.
apiVersion: v1
kind: Secret
metadata:
  name: coordinator-token
  namespace: driving
type: Opaque
stringData:
  COORDINATOR_TOKEN: change-me
