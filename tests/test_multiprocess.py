"""Multi-controller run on the CPU: 2 processes x 4 devices through ``jax.distributed``.

``launch/local.sh 2`` starts this file as a worker twice; each process joins the run through
``d4m_jax.distributed.initialize`` (coordinator on 127.0.0.1, gloo collectives), builds the
global 8-device mesh (fsdp 4 x context 2, so both FSDP gathers and the context-parallel
all-to-all cross the process boundary), and runs two tiny world-model train steps. Process 0
writes the losses and the gathered parameters; the test repeats the same steps in-process on
its 8 fake devices and compares.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOCAL_SH = os.path.join(REPO, "launch", "local.sh")
MESH = dict(data=1, fsdp=4, context=2, tensor=1)
STEPS = 2


def run_tiny_steps():
  """Two train steps of the fp32 tiny DiT on the global mesh.

  Returns:
    (losses [STEPS] float64, {param path: full fp32 array}) on every process.
  """
  import jax
  from jax.experimental import multihost_utils

  from d4m_jax import distributed
  from d4m_jax import sharding as shd
  from d4m_jax.data import synthetic
  from d4m_jax.models import dit, dit_config
  from d4m_jax.training import ema as ema_lib
  from d4m_jax.training import optimizer as optim_lib
  from d4m_jax.training import train_state as ts_lib
  from d4m_jax.training import train_step as step_lib
  from d4m_jax.training import trainer
  from d4m_jax.training import world_model_loss as wml

  jax.config.update("jax_threefry_partitionable", True)  # as experiments/runtime.setup
  cfg = dit_config.tiny_config(dtype="float32")
  graphdef, _ = dit.init_abstract(cfg)
  tx = optim_lib.make_optimizer(optim_lib.OptimConfig(lr=1e-3, schedule="constant"))
  init_fn = ts_lib.make_init_fn(lambda r: dit.DiT(cfg, rngs=r), tx, use_ema=True)
  loss_cfg = wml.WorldModelLossConfig()
  loss_fn = lambda p, b, r: wml.world_model_loss(p, graphdef, b, r, loss_cfg)
  step_fn = step_lib.make_train_step(loss_fn, tx, ema_lib.ema_gamma(0.1))
  mesh = shd.make_mesh(shd.MeshConfig(**MESH))
  rules = shd.DEFAULT_RULES
  state, shardings, _ = ts_lib.create_train_state(init_fn, tx, jax.random.key(0), mesh, rules)
  data = synthetic.SyntheticLatentVideos(
    batch_size=4, frames=4, height=8, width=8, channels=16, text_tokens=8, text_dim=32
  )
  logical = {"latent": (shd.BATCH, shd.TIME), "text": (shd.BATCH,)}
  shapes = {k: v.shape for k, v in data.batch(0).items()}
  bs = step_lib.batch_sharding(logical, mesh, rules, shapes)
  batches = [trainer.to_global(data.batch(i), bs) for i in range(STEPS)]
  jitted = step_lib.jit_train_step(step_fn, shardings, bs, mesh, rules)
  step = jitted.lower(state, batches[0], jax.random.key(1)).compile()
  # A gloo collective waits only 30 s for its peers; line the processes up after compiling.
  distributed.barrier("tiny_step_compiled")
  losses = []
  for batch in batches:
    state, metrics = step(state, batch, jax.random.key(1))
    losses.append(float(metrics["train/loss"]))
  flat = jax.tree_util.tree_flatten_with_path(state.params)[0]
  gathered = multihost_utils.process_allgather([leaf for _, leaf in flat], tiled=True)
  params = {jax.tree_util.keystr(p): np.asarray(g) for (p, _), g in zip(flat, gathered)}
  return np.asarray(losses), params


def _worker(out_path: str) -> None:
  from d4m_jax import distributed

  layout = distributed.initialize()
  import jax

  assert layout.num_processes == 2 and jax.process_count() == 2, layout
  assert jax.device_count() == 8 and jax.local_device_count() == 4, jax.devices()
  losses, params = run_tiny_steps()
  if distributed.is_primary():
    from d4m_jax.data import atomic

    with atomic.atomic_path(out_path, suffix=".npz") as tmp:
      np.savez(tmp, losses=losses, **{f"p:{k}": v for k, v in params.items()})
  print(f"process {layout.process_id}: losses {losses.tolist()}", flush=True)


@pytest.mark.slow
def test_two_processes_match_single_process(tmp_path):
  import jax

  assert jax.device_count() == 8, "needs tests/conftest.py's 8 fake CPU devices"
  out = str(tmp_path / "multi.npz")
  env = dict(os.environ)
  env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
  env["D4M_CPU_DEVICES"] = "4"
  env.pop("D4M_DISTRIBUTED", None)
  # No persistent compilation cache in the workers: a cache hit in one process and a compile
  # in the other would put them minutes apart before their first collective.
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
  t0 = time.perf_counter()
  proc = subprocess.Popen(
    ["bash", LOCAL_SH, "2", sys.executable, __file__, "worker", out],
    cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
  )
  try:
    stdout, _ = proc.communicate(timeout=300)
  except subprocess.TimeoutExpired:
    proc.terminate()  # local.sh's TERM trap stops both workers' process groups
    stdout, _ = proc.communicate()
    pytest.fail(f"workers timed out after 300 s:\n{stdout[-4000:]}")
  multi_s = time.perf_counter() - t0
  assert proc.returncode == 0, f"workers failed ({multi_s:.0f} s):\n{stdout[-6000:]}"
  assert "[1] process 1: losses" in stdout, stdout[-2000:]
  multi = np.load(out)
  losses, params = run_tiny_steps()
  # Same program and data; only the reduction order differs (gloo vs in-process all-reduce of
  # fp32 partial sums), so agreement is float32 round-off: 1e-5 relative on the loss, and
  # parameters after 2 AdamW steps of lr 1e-3 within 1e-5 absolute (Adam's normalised update
  # can amplify a round-off difference in a near-zero gradient to a fraction of lr).
  np.testing.assert_allclose(multi["losses"], losses, rtol=1e-5)
  assert losses[1] != losses[0]  # the second step saw updated parameters
  keys = sorted(k[2:] for k in multi.files if k.startswith("p:"))
  assert keys == sorted(params), "parameter trees differ"
  for k in keys:
    np.testing.assert_allclose(multi["p:" + k], params[k], rtol=1e-4, atol=1e-5, err_msg=k)


def _env(address, count, rank):
  return {"D4M_COORDINATOR_ADDRESS": address, "D4M_NUM_PROCESSES": count, "D4M_PROCESS_ID": rank}


def test_resolve_reads_each_launcher_environment():
  from d4m_jax import distributed as dist

  assert dist.resolve({}).source == "single"
  local = _env("127.0.0.1:1234", "2", "1")
  assert dist.resolve(local) == dist.ProcessLayout("env", 2, 1, "127.0.0.1:1234")
  assert dist.resolve({**local, "D4M_DISTRIBUTED": "0"}).source == "single"
  assert dist.resolve({**local, "D4M_NUM_PROCESSES": "1", "D4M_PROCESS_ID": "0"}).source == "single"
  k8s = {"D4M_COORDINATOR_ADDRESS": "d4m-train-0.d4m-train:12321", "D4M_NUM_PROCESSES": "4",
         "JOB_COMPLETION_INDEX": "3"}
  assert dist.resolve(k8s) == dist.ProcessLayout("kubernetes", 4, 3, "d4m-train-0.d4m-train:12321")
  slurm = {"SLURM_STEP_NODELIST": "gpu[001-004]", "SLURM_NTASKS": "32", "SLURM_PROCID": "9"}
  assert dist.resolve(slurm) == dist.ProcessLayout("slurm", 32, 9)  # coordinator left to JAX
  # A batch script's own shell (no srun step) stays single-process instead of hanging.
  assert dist.resolve({"SLURM_NTASKS": "32", "SLURM_PROCID": "0"}).source == "single"
  explicit = dist.resolve({}, coordinator_address="h:1", num_processes=3, process_id=2)
  assert (explicit.source, explicit.num_processes, explicit.process_id) == ("explicit", 3, 2)


@pytest.mark.parametrize("env, match", [
  ({"D4M_COORDINATOR_ADDRESS": "h:1", "D4M_NUM_PROCESSES": "2"}, "D4M_PROCESS_ID"),
  (_env("h:1", "2", "2"), r"outside \[0, 2\)"),
  (_env("h", "2", "0"), "needs a port"),
  (_env("h:1", "two", "0"), "not an integer"),
  ({"D4M_DISTRIBUTED": "1"}, "no process layout found"),
  ({"D4M_DISTRIBUTED": "yes"}, "must be unset, 0 or 1"),
])
def test_resolve_rejects_bad_layouts(env, match):
  from d4m_jax import distributed as dist

  with pytest.raises(ValueError, match=match):
    dist.resolve(env)


def test_initialize_is_a_noop_for_one_process():
  import jax

  from d4m_jax import distributed as dist

  first = dist.initialize(env={})
  assert first.source == "single" and not jax.distributed.is_initialized()
  assert dist.initialize(env={}) is first  # idempotent
  assert dist.is_primary() and jax.process_count() == 1


def test_launch_scripts_parse():
  for name in ("local.sh", "slurm.sbatch"):
    path = os.path.join(REPO, "launch", name)
    proc = subprocess.run(["bash", "-n", path], capture_output=True, text=True)
    assert proc.returncode == 0, f"{name}: {proc.stderr}"
  sbatch = open(os.path.join(REPO, "launch", "slurm.sbatch")).read()
  assert "#SBATCH --ntasks-per-node=8" in sbatch and "#SBATCH --gpus-per-node=8" in sbatch
  assert "srun" in sbatch and "D4M_DISTRIBUTED=1" in sbatch
  usage = subprocess.run(["bash", LOCAL_SH, "x"], capture_output=True, text=True)
  assert usage.returncode == 2 and "usage" in usage.stderr
  # One failing process stops the run with its status, without waiting for the other.
  t0 = time.perf_counter()
  fail = subprocess.run(
    ["bash", LOCAL_SH, "2", "bash", "-c",
     '[ "$D4M_PROCESS_ID" = 1 ] && sleep 2 && exit 3; '
     'echo "id $D4M_PROCESS_ID of $D4M_NUM_PROCESSES"; sleep 60'],
    capture_output=True, text=True, timeout=30,
  )
  assert fail.returncode == 3 and time.perf_counter() - t0 < 20, fail
  assert "[0] id 0 of 2" in fail.stdout


def test_kubernetes_manifests_wire_the_coordinator():
  yaml = pytest.importorskip("yaml")
  for name, coordinator in (
    ("k8s_jobset.yaml", "d4m-train-workers-0-0.d4m-train:12321"),
    ("k8s_indexed_job.yaml", "d4m-train-0.d4m-train:12321"),
  ):
    docs = list(yaml.safe_load_all(open(os.path.join(REPO, "launch", name))))
    jobs = [d for d in docs if d["kind"] in ("Job", "JobSet")]
    assert len(jobs) == 1, name
    job = jobs[0]
    if job["kind"] == "JobSet":
      assert job["spec"]["network"]["enableDNSHostnames"] is True
      (replicated,) = job["spec"]["replicatedJobs"]
      # Pod DNS: <jobset>-<replicatedJob>-<job index>-<pod index>.<jobset>.
      assert coordinator.startswith(f"{job['metadata']['name']}-{replicated['name']}-0-0.")
      job_spec = replicated["template"]["spec"]
    else:
      (service,) = [d for d in docs if d["kind"] == "Service"]
      assert service["spec"]["clusterIP"] == "None"  # headless: one DNS record per pod
      assert job["spec"]["template"]["spec"]["subdomain"] == service["metadata"]["name"]
      job_spec = job["spec"]
    assert job_spec["completionMode"] == "Indexed"  # JOB_COMPLETION_INDEX = process id
    (container,) = job_spec["template"]["spec"]["containers"]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert env["D4M_COORDINATOR_ADDRESS"] == coordinator, name
    assert int(env["D4M_NUM_PROCESSES"]) == job_spec["parallelism"] == job_spec["completions"]
    port = int(coordinator.rsplit(":", 1)[1])
    assert port in [p["containerPort"] for p in container["ports"]]
    from d4m_jax import distributed as dist

    layout = dist.resolve({**env, "JOB_COMPLETION_INDEX": "0"})
    assert (layout.source, layout.process_id) == ("kubernetes", 0)


if __name__ == "__main__":
  if len(sys.argv) == 3 and sys.argv[1] == "worker":
    sys.path.insert(0, REPO)
    _worker(sys.argv[2])
  else:
    sys.exit("usage: python tests/test_multiprocess.py worker OUT.npz")
