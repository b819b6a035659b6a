# kubectl apply -k deploy/kubernetes        (after creating the Secret ride-secrets: see secret.example.yaml)
# Every manifest of the fleet; docs/operations.md, "Fleet deployment". tests/deploy/test_manifests.py
# checks that each *.yaml here but the *.example.yaml files is listed.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: ride
resources:
  - namespace.yaml
  - redis.yaml
  - maps-pvc.yaml
  - ride-deployment.yaml
  - ride-service.yaml
  - ride-pdb.yaml
images:
  - name: ride-serve          # docker build -f docker/Dockerfile.serve -t ride-serve .; push it and set newName/newTag
    newTag: latest
