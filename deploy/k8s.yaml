# Config of dagster_k8s.k8s_job_executor (MAPTCA_EXECUTOR=k8s): one Kubernetes job per step.
# The run itself is launched by the K8sRunLauncher of the instance (dagster.yaml on the cluster).
job_namespace: maptca
max_concurrent: 16
image_pull_policy: IfNotPresent
env_vars:
  - DAGSTER_HOME=/opt/dagster/dagster_home
  - MAPTCA_EXECUTOR=k8s
step_k8s_config:
  container_config:
    resources:
      requests: {cpu: "2", memory: 8Gi}
      limits: {cpu: "4", memory: 16Gi}
per_step_k8s_config:
  # the training steps on GPU nodes (set dappo_checkpoint.device=cuda in the run config, e.g. the paper preset)
  dappo_checkpoint:
    container_config:
      resources:
        limits: {nvidia.com/gpu: "1", cpu: "16", memory: 64Gi}
    pod_spec_config:
      node_selector: {accelerator: nvidia}
