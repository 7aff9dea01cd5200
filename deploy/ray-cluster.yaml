# A Ray cluster on machines you already have (no cloud provider): one head, several
# workers. Start it with `ray up deploy/ray-cluster.yaml`, then run
#   early train --ray --ray-address <head ip>:6379 --connect tcp/<router host>:7447 ...
# so that actors and RRT* workers are Ray actors spread over the workers (restarted
# by Ray if they die), while the learner runs where `early train` runs.
cluster_name: early
provider:
  type: local
  head_ip: 10.0.0.1            # replace with your head node
  worker_ips: [10.0.0.2, 10.0.0.3]
auth:
  ssh_user: early
max_workers: 2
setup_commands:
  # The same locked environment as the head: clone the repo and sync it.
  - test -d ~/early || git clone <your early repository> ~/early
  - cd ~/early && python3 -m pip install -q uv && python3 -m uv sync --locked
head_start_ray_commands:
  - ray stop
  - ~/early/.venv/bin/ray start --head --port=6379
worker_start_ray_commands:
  - ray stop
  - ~/early/.venv/bin/ray start --address=$RAY_HEAD_IP:6379
