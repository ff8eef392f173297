# The KubeRay CRDs (unmodified) that tests/test_deploy.py validates deploy/kuberay/*.yaml
# against: the operator version the manifests need is v1.6.0 or newer (spec.authOptions with
# secretName); these are the files of the latest v1.6 release. Update all three fields
# together when moving to a newer operator.
kuberay_version: v1.6.2
commit: 598eb66aa077c55ae04fa87b192238a3ec184e88
files:
  ray.io_rayclusters.yaml:
    url: https://raw.githubusercontent.com/ray-project/kuberay/v1.6.2/ray-operator/config/crd/bases/ray.io_rayclusters.yaml
    sha256: 1d51d8c4ce065b22c2069af0ebd72ae25f4a6968e5c5f93a3106ba6fc35bcc1d
  ray.io_rayjobs.yaml:
    url: https://raw.githubusercontent.com/ray-project/kuberay/v1.6.2/ray-operator/config/crd/bases/ray.io_rayjobs.yaml
    sha256: ecae45d9a5dc1be68f1074ba784c495ef9d439d295253b61e1bd51f7b08522f5
