"""A long life: act latency, memory, load time, the z-score phase, checkpoints, the registry and the
dashboard of one policy with 40, 200 and 500 stages.

For each stage count it grows synthetic stages with the generator of ``routing_overhead.py``
(random adapters and discriminators of the CLARE preset's sizes; the shallowest layer expands every
stage, every other layer with probability 0.3). It writes every stage's checkpoint and a stage record
of the size a real one has: z-scores and statistics against every earlier discriminator. It then
records the policy in a fresh registry, as an imported export would be, with one evaluation column
every ten stages and the diagonal. Per row:

- checkpoint: the base's and the stages' bytes on disk, and the mean bytes per stage;
- load: a fresh process loads the version (``load_version``), timed, with its resident memory after
  the load and after the first routed call (which stacks the discriminators);
- z-score phase: the evidence a new stage computes against every earlier discriminator
  (``trainer._evidence``) on ``max_feature_frames`` features per layer;
- act: the p50 and p90 latency of act through HTTP msgpack (one kept-alive connection, as
  ``ClareClient``), the API under uvicorn as its own process; the first act, which loads the version
  in the server, apart;
- registry and dashboard: the p50 of ``GET`` the policy, the first page of its stages,
  discriminators, adapters and evaluations, and the dashboard's policy page.

Targets (issue 29), at 500 stages: the dashboard's policy page in under 1 s, ``GET .../stages``
(first page) in under 100 ms.

    OMP_NUM_THREADS=1 python benchmarks/long_life.py [--preset small] [--stages 40 200 500] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks")]

import act_latency  # noqa: E402
import routing_overhead  # noqa: E402

from clare.continual import ClareConfig, ClarePolicy, LayerRecord, StageRecord  # noqa: E402
from clare.continual.checkpoint import save_base, save_stage  # noqa: E402
from clare.continual.trainer import _evidence  # noqa: E402

STAGES = (40, 200, 500)
TARGET_DASHBOARD_S = 1.0
TARGET_STAGES_PAGE_S = 0.1
EVALUATION_EVERY = 10
LOADER = """
import json, sys, time
from pathlib import Path
def rss():
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1]) * 1024
import torch
torch.set_num_threads(1)
from clare.continual import load_version
before = rss()
began = time.perf_counter()
model = load_version(sys.argv[1], sorted(Path(sys.argv[2]).iterdir(), key=lambda p: int(p.name)))
loaded = time.perf_counter() - began
after_load = rss()
batch = {"observation.state": torch.zeros(1, model.base.config.schema.state_dim), "task": ["t"]}
model.predict_action_chunk(batch, seed=0)
print(json.dumps({"load_s": loaded, "rss_before": before, "rss_loaded": after_load, "rss_routed": rss()}))
"""


def log(message: str) -> None:
    print(f"[long_life {time.strftime('%H:%M:%S')}] {message}", flush=True)


def directory_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def synthetic_record(model: ClarePolicy, stage: int, rng: np.random.Generator) -> StageRecord:
    """What a real stage's record holds, with made-up numbers of the right shapes."""
    gamma = model.config.gamma
    sizes = model.stage_parameters(stage)
    layers = []
    for layer in model.expandable():
        expanded = bool(layer.adapters_of_stage(stage))
        z = rng.uniform(gamma + 0.1, gamma + 20, size=stage - 1)
        if not expanded and stage > 1:
            z[rng.integers(stage - 1)] = rng.uniform(0, gamma)
        d = layer.discriminator_of(stage)
        layers.append(
            LayerRecord(
                name=layer.name,
                z_scores=z.tolist(),
                mean_errors=rng.uniform(1, 5, size=stage - 1).tolist(),
                expanded=expanded,
                reason="synthetic",
                adapter=layer.link_of(stage),
                discriminator=stage - 1,
                links=list(layer.links[:stage]),
                adapter_parameters=sizes[layer.name][0],
                discriminator_parameters=sizes[layer.name][1],
                discriminator_loss=float(rng.uniform(0.1, 1)),
                error_mean=float(d.error_mean),
                error_std=float(d.error_std),
                error_std_effective=float(d.error_std),
                prior_statistics=[[2.0, 0.7]] * (stage - 1),
            )
        )
    return StageRecord(stage, [f"task {stage}"], 1000, layers, {"total": 60.0}, 0.1, "absolute")


def register(
    data_dir: Path, model: ClarePolicy, base_dir: Path, stage_dirs: list[Path], records: list
) -> str:
    """Record the policy in the registry under ``data_dir`` as an import would: ready stages, their
    modules, one dataset, evaluations every EVALUATION_EVERY stages and on the diagonal."""
    from service.core.config import Settings
    from service.registry import datasets, evaluations, policies, stages
    from service.registry.modules import record_stage_modules
    from service.registry.session import session_scope
    from service.store import make_store
    from service.store.manifest import put_directory

    settings = Settings(data_dir=data_dir)
    store = make_store(settings)
    data = data_dir / "dataset.bin"
    data.write_bytes(b"synthetic")
    name = f"life-{len(stage_dirs)}"
    with session_scope(settings.database_url) as session:
        policy = policies.create(
            session, name, "synthetic", model, put_directory(store, base_dir), len(stage_dirs)
        )
        dataset = datasets.create(
            session,
            policy.id,
            sha256=store.put_file(data),
            format="hdf5",
            filename="synthetic.hdf5",
            tasks=["task"],
            num_episodes=10,
            num_frames=1000,
            size_bytes=data.stat().st_size,
            fps=10,
            artifact_key=store.put_file(data),
            ignored_features={},
        )
        for index, (directory, record) in enumerate(zip(stage_dirs, records, strict=True), start=1):
            stage = stages.create_imported(
                session,
                policy_id=policy.id,
                index=index,
                dataset_id=dataset.id,
                hyperparameters={},
                config=model.config,
                record=record.to_dict(),
                timings=record.timings,
                artifact_key=put_directory(store, directory),
            )
            session.flush()
            record_stage_modules(session, stage, record)
            columns = [index] + ([] if index % EVALUATION_EVERY else list(range(1, index)))
            for task in columns:
                evaluations.record(session, policy.id, task, index, f"task {task}", 0.8, 10)
        session.commit()
    return name


def p50(client: httpx.Client, url: str, repeats: int) -> tuple[float, int]:
    """Median seconds of ``repeats`` GETs after one untimed; the answer's size in bytes."""
    size = len(client.get(url).raise_for_status().content)
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        client.get(url).raise_for_status()
        times.append(time.perf_counter() - began)
    return statistics.median(times), size


def measure(preset: str, clare: str, count: int, acts: int, repeats: int, scratch: Path) -> dict:
    row: dict = {"preset": preset, "clare": clare, "stages": count}
    log(f"{preset}/{clare}: growing {count} stages")
    base = routing_overhead.make_base(preset, 0)
    model = ClarePolicy(base, ClareConfig.preset(clare)).eval()
    root = scratch / f"{preset}-{count}"
    base_dir = save_base(model, root / "base")
    routing_overhead.synthesize_stages(model, count, seed=count)
    rng = np.random.default_rng(count)
    stage_dirs = [save_stage(model, n, root / "stages" / str(n)) for n in range(1, count + 1)]
    records = [synthetic_record(model, n, rng) for n in range(1, count + 1)]
    row["adapters"] = sum(len(layer.adapters) for layer in model.expandable())
    row["base_bytes"] = directory_bytes(base_dir)
    row["stage_bytes"] = directory_bytes(root / "stages")
    row["bytes_per_stage"] = row["stage_bytes"] / count
    row["parameters_per_stage"] = (
        sum(sum(map(sum, model.stage_parameters(n).values())) for n in range(1, count + 1)) / count
    )

    log("loading the version in a fresh process")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    loaded = json.loads(
        subprocess.run(
            [sys.executable, "-c", LOADER, str(base_dir), str(root / "stages")],
            capture_output=True,
            text=True,
            check=True,
            env=env,
            cwd=ROOT,
        ).stdout.splitlines()[-1]
    )
    row.update(loaded)
    row["resident_bytes_per_stage"] = (loaded["rss_routed"] - loaded["rss_before"]) / count

    log("the z-score phase of stage n+1")
    config = model.config
    features = {
        layer.name: torch.randn(config.max_feature_frames, layer.in_features) for layer in model.expandable()
    }
    began = time.process_time()
    _evidence(model, features, config)
    row["zscore_phase_s"] = time.process_time() - began
    row["zscore_frames"] = config.max_feature_frames

    data_dir = scratch / f"registry-{preset}-{count}"
    admin, robot_key = act_latency.registry_with_keys(data_dir)
    name = register(data_dir, model, base_dir, stage_dirs, records)
    port = act_latency.free_port()
    log(f"serving {name} on port {port}")
    server = act_latency.start_server(data_dir, port, 1)
    try:
        url = f"http://127.0.0.1:{port}"
        robot = act_latency.Robot(url, name, robot_key, "http")
        # a new state every call, one instruction, as a robot over an episode (routing_overhead.Observations)
        bodies = [
            act_latency.encode(act_latency.observation(base.config.schema, rng), "msgpack")
            for _ in range(routing_overhead.OBSERVATIONS)
        ]
        began = time.perf_counter()
        robot.act(*bodies[0])
        row["first_act_s"] = time.perf_counter() - began
        latencies = []
        for call in range(acts):
            began = time.perf_counter()
            robot.act(*bodies[(call + 1) % len(bodies)])
            latencies.append(time.perf_counter() - began)
        robot.close()
        row["act_p50_ms"] = 1e3 * float(np.percentile(latencies, 50))
        row["act_p90_ms"] = 1e3 * float(np.percentile(latencies, 90))
        log("registry and dashboard")
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {admin}"}, timeout=120) as client:
            for key, path in (
                ("policy", f"/v1/policies/{name}"),
                ("stages_page", f"/v1/policies/{name}/stages"),
                ("discriminators_page", f"/v1/policies/{name}/discriminators"),
                ("adapters_page", f"/v1/policies/{name}/adapters"),
                ("evaluations_page", f"/v1/policies/{name}/evaluations"),
                ("dashboard", f"/dashboard/policies/{name}"),
                ("dashboard_live", f"/dashboard/policies/{name}/live"),
            ):
                row[f"{key}_s"], row[f"{key}_bytes"] = p50(client, path, repeats)
    finally:
        server.terminate()
        server.wait(30)
    row["load_average"] = os.getloadavg()[0]
    return row


# (row key, column title, scale, format)
HEADER = (
    ("stages", "stages", 1, "{}"),
    ("adapters", "adapters", 1, "{}"),
    ("act_p50_ms", "act p50 ms", 1, "{:.1f}"),
    ("act_p90_ms", "act p90 ms", 1, "{:.1f}"),
    ("first_act_s", "first act s", 1, "{:.2f}"),
    ("load_s", "load s", 1, "{:.2f}"),
    ("rss_routed", "RSS MB", 1e-6, "{:.0f}"),
    ("zscore_phase_s", "z-phase s", 1, "{:.2f}"),
    ("stage_bytes", "stages MB", 1e-6, "{:.1f}"),
    ("bytes_per_stage", "KB/stage", 1e-3, "{:.1f}"),
    ("resident_bytes_per_stage", "RSS KB/stage", 1e-3, "{:.1f}"),
    ("policy_s", "policy ms", 1e3, "{:.0f}"),
    ("stages_page_s", "stages ms", 1e3, "{:.0f}"),
    ("discriminators_page_s", "discr. ms", 1e3, "{:.0f}"),
    ("adapters_page_s", "adapters ms", 1e3, "{:.0f}"),
    ("evaluations_page_s", "evals ms", 1e3, "{:.0f}"),
    ("dashboard_s", "dashboard ms", 1e3, "{:.0f}"),
    ("dashboard_live_s", "live ms", 1e3, "{:.0f}"),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", nargs="+", default=["small"], help="policy presets (tiny, small)")
    parser.add_argument("--clare", default="small", help="CLARE preset")
    parser.add_argument("--stages", type=int, nargs="+", default=list(STAGES))
    parser.add_argument("--acts", type=int, default=100, help="timed act calls per row")
    parser.add_argument("--repeats", type=int, default=10, help="timed GETs per registry and dashboard page")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if min(args.stages) <= 0 or args.acts <= 0 or args.repeats <= 0:
        parser.error("--stages, --acts and --repeats must be positive")
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="clare-long-life-") as scratch:
        for preset in args.preset:
            for count in args.stages:
                rows.append(measure(preset, args.clare, count, args.acts, args.repeats, Path(scratch)))
                log(json.dumps(rows[-1]))
    print(
        f"load average before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus"
    )
    print(f"{'preset':>8} " + " ".join(f"{title:>13}" for _, title, _, _ in HEADER))
    for row in rows:
        cells = (form.format(row[key] * scale) for key, _, scale, form in HEADER)
        print(f"{row['preset']:>8} " + " ".join(f"{c:>13}" for c in cells))
    for row in rows:
        if row["stages"] == 500:
            for key, target, what in (
                ("dashboard_s", TARGET_DASHBOARD_S, "the dashboard's policy page"),
                ("stages_page_s", TARGET_STAGES_PAGE_S, "GET .../stages, first page"),
            ):
                verdict = "meets" if row[key] < target else "misses"
                print(
                    f"{row['preset']}, 500 stages: {what} in {1e3 * row[key]:.0f} ms "
                    f"({verdict} < {1e3 * target:.0f} ms)"
                )
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    "args": {k: str(v) for k, v in vars(args).items()},
                    "commit": routing_overhead.commit(),
                    "load_before": load_before[0],
                    "rows": rows,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
