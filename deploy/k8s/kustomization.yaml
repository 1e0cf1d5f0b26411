# kubectl apply -k deploy/k8s   (after creating the token Secret, see secret.example.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: driving
resources:
  - namespace.yaml
  - coordinator.yaml
  - worker.yaml
images:
  - name: driving-coordinator
    newTag: latest
  - name: driving-worker
    newTag: latest
