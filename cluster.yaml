# Ray cluster-launcher file for wmrmoe_ray (AWS). No hyperparameters here: sweeps live in
# tune_configs/, method settings in the package. See README "Running on a cluster".
#
#   ray get-auth-token --generate          # once, on your machine: the cluster's token
#   ray up cluster.yaml                    # head node; workers start as sweeps need them
#   ray dashboard cluster.yaml             # tunnel: the dashboard and jobs API on 127.0.0.1:8265
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- wmrmoe tune tune_configs/seeds.yaml
#
# Token authentication (Ray's default) stays on: the token is copied to every node by
# file_mounts, and the dashboard binds to 127.0.0.1 on the head, reachable only through the tunnel.
cluster_name: wmrmoe

max_workers: 16
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # driver of `wmrmoe tune` and the trials' learners when no GPU learner node is up
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: ami-0a0e5d9c7acc336f1  # Ubuntu 22.04 (us-west-2); replace for other regions
    resources: {CPU: 8}
    min_workers: 0
    max_workers: 0
  cpu_rollout:
    # env runners: one CPU per runner (each rollout worker is single-threaded); scale with max_workers and
    # the sweep's runners.num_env_runners
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: ami-0a0e5d9c7acc336f1
    resources: {CPU: 32, rollout: 32}
    min_workers: 0
    max_workers: 12
  gpu_learner:
    # optional: `wmrmoe train --learner-device cuda` for the central learner
    node_config:
      InstanceType: g5.2xlarge
      ImageId: ami-0a0e5d9c7acc336f1
    resources: {CPU: 8, GPU: 1}
    min_workers: 0
    max_workers: 4

head_node_type: head

file_mounts:
  ~/wmrmoe_ray: .
  ~/.ray/auth_token: ~/.ray/auth_token

rsync_exclude: [".venv", "runs", "**/__pycache__", ".git"]

# The same pinned install as the README (torch first: an unpinned torch pulls a CUDA build).
setup_commands:
  - sudo apt-get update -y && sudo apt-get install -y python3.11 python3.11-venv
  - test -d ~/venv || python3.11 -m venv ~/venv
  - ~/venv/bin/pip install -q torch==2.13.0
  - ~/venv/bin/pip install -q -c ~/wmrmoe_ray/constraints.txt -e ~/wmrmoe_ray
  - grep -q 'venv/bin' ~/.bashrc || echo 'export PATH=$HOME/venv/bin:$PATH' >> ~/.bashrc

head_start_ray_commands:
  - ~/venv/bin/ray stop
  - ulimit -n 65536; ~/venv/bin/ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml --disable-usage-stats

worker_start_ray_commands:
  - ~/venv/bin/ray stop
  - ulimit -n 65536; ~/venv/bin/ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
