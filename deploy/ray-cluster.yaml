# A Ray cluster on machines you already have (no cloud provider): one head, several
# workers, each with this repository checked out at ~/early. From your own checkout:
#   .venv/bin/ray up deploy/ray-cluster.yaml
# then, on the head (or any host that reaches it), with the site's zenoh router up:
#   .venv/bin/early train --task nav-1 --ray-address <head ip>:6379 \
#       --connect tls/<router host>:7448 --zenoh-config deploy/zenoh-client-tls \
#       --metrics-host <this host's ip>
# so that actors and RRT* workers are Ray actors spread over the nodes (restarted by Ray
# if they die), while the learner and the broker run where `early train` runs, and
#   .venv/bin/early experiment --out experiments/grid --ray-address <head ip>:6379 --jobs 4
# trains a grid's runs on the nodes. `.venv/bin/ray down deploy/ray-cluster.yaml` stops it.
cluster_name: early
provider:
  type: local
  head_ip: 10.0.0.1            # replace with your head node
  worker_ips: [10.0.0.2, 10.0.0.3]
auth:
  ssh_user: early
max_workers: 2
setup_commands:
  # The same locked environment on every node, at the same path as the head's.
  - test -d ~/early || git clone <your early repository> ~/early
  - cd ~/early && python3 -m pip install -q uv && python3 -m uv sync --locked
# Ray's own local-cluster defaults (ray/autoscaler/local/defaults.yaml), with Ray from the
# venv: `ray` alone is not on PATH over ssh.
head_start_ray_commands:
  - ~/early/.venv/bin/ray stop
  - ulimit -c unlimited; ~/early/.venv/bin/ray start --head --port=6379 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ~/early/.venv/bin/ray stop
  - ~/early/.venv/bin/ray start --address=$RAY_HEAD_IP:6379
