"""The paper's tables at the scale that shows them, on one GPU machine, in resumable stages.

    python -m experiments.reproduce --out runs/repro [--stages a,b] [--models v1,v2] [--sizes k=v,...] [--scale paper|smoke]
        [--init-from SRC]

Stages (each skips what an earlier run left complete on disk, so a stage cut at a time limit resumes):
  data1 / data1n  paper_1obj, test_1obj (held out: another seed, all test) [, novel: novel objects and views]
  data2           paper_2obj, test_2obj, varfinger (other effectors), novel
  data_many       test_1obj, test_2obj, test_3obj, test_4obj: held-out scenes of 1-4 objects, which eval1/eval2 add
  train1 / train2 every model variant on 1 / 2 objects, all at once on the GPU (train, both)
  eval1 / eval2   Tables 1-3, multi-step errors, novel split, on the held-out sets (eval, both)
  control1/2      Table 4 in MuJoCo: ours from perception (control_views and 3 views), ours with the
                  true state (ablation), xyz (control, with control_mjx: the MJX bound); success
                  within 2, 3 and 5 cm; control1_far: ours and xyz with goals 20-35 cm away;
                  control2_keep: two objects, the second to stay in place (each within 5 cm); the
                  episodes are split between the trained seeds (control_shards processes take them in turn)
  tables          OUT/report/tables_<n>obj.md: steps each model needed, errors per seed, paired intervals
  report          OUT/report: eval tables and figures, Table 4, and the tables stage
  bench (bench_enc, bench_train, bench_sim)  GPU benchmarks; run them alone on the GPU

Models: every kind (ours, ours-depth, xyz, 2d-multiview) in the push's frame (the paper configs) and,
with frames=2, ours, xyz and 2d-multiview also in the paper's world frame ("<kind>_world"); with
precisions=2, ours also trained in bf16 ("ours_bf16", paired against f32); seeds 0..seeds-1 each.
--models keeps some variants (e.g. ours,ours_world,xyz). Each trains until its validation error (the
training set's own test split) has not fallen for `patience` evaluations `eval_every` steps apart, or
`steps`, and keeps its best checkpoint; evaluation uses that one.
chunk_s > 0 stops every run after that many seconds, resumable; leave_at > 0 (Unix seconds) stops
every run, resumable, at that time (scripts/device/run.sh sets it to its call's end); train_s > 0 ends
every run after that many seconds with its best checkpoint (final_metrics.json records how each run ended).
--init-from SRC (an earlier --out): each run starts from the run of its name in SRC (its selected parameters,
a fresh optimizer) at the training config's learning rate times lr_decay_factor: a second phase at the
decayed rate, validation-selected like any run (its start included); not in the paper.

Sizes (--sizes k=v; the paper scale's defaults are in SCALES): n1, n2, t1, t2, n_var, n_novel
(trajectories), seeds, frames, precisions, steps, eval_every, patience, lr_decays (learning-rate decays on
a plateau before patience stops a run; decay_best=1: each from the selected checkpoint, a fresh Adam), batch,
episodes, control_views (n1, n2 and these seven: the configs' own unless given), chunk_s, leave_at, train_s,
eval_parallel / control_parallel (evaluations / control processes at once on the GPU), ablations
(0: Table 4 without its 3-view and true-state rows of ours); --sizes may be given more than once (later
values win). Options beyond the paper for ours and ours-depth: unroll=U (teacher-forced unrolls),
mask_input=1, head_s2=1 (stride-2 first head conv), bf16=1; for every model: l2=1 (squared translation
loss), rot_sin=1 (the square root of eq. 1's rotation term), augment=1 (quarter-turn augmentation; 2: the
grid's 8 symmetries, mirror images included). --scale smoke runs the stages at toy sizes on a CPU.
Results and what they mean: docs/RESULTS.md; device calls: scripts/device/.
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time

import numpy as np

from envs import cli
from envs.cli import ConfigError
from envs.fileio import write_json_atomic, write_text_atomic

PY = sys.executable
MODELS = ("ours", "ours-depth", "xyz", "2d-multiview")
# The paper configs turn every kind's push frame on (`ModelKind.push_frame_field`); the paper's world-frame
# form of a kind is its variant "<kind>_world". ours-depth is trained in the default frame only.
WORLD_KINDS = ("ours", "xyz", "2d-multiview")
# With precisions=2, ours also trains in bf16 ("ours_bf16"), paired against f32 in the tables: bf16
# training is the default only once its accuracy equals f32's within a paired interval.
BF16_KINDS = ("ours",)

# Sizes whose None (the paper scale's) leaves the config's own, the one source of those defaults: the
# training sets' sizes (envs/configs/paper_<n>obj.py), the training settings of TRAIN_SIZES
# (experiments/configs/paper_<n>obj.py and experiments.train.default_config) and Table 4's episodes and views
# (episodes, control_views: experiments.control.default_config's episodes and num_views).
TRAIN_SIZES = {"steps": "train.steps", "batch": "train.batch_size", "eval_every": "eval.every",
               "patience": "train.patience", "lr_decays": "train.lr_decays"}
CONFIG_SIZES = ("n1", "n2", *TRAIN_SIZES, "episodes", "control_views")

# Sizes: trajectories per dataset, training seconds per model, batch, control episodes.
SCALES = {
    "paper": dict(n1=None, n2=None, n_var=48, n_novel=48, t1=96, t2=48, t3=48, t4=48, train_s=0, chunk_s=0, leave_at=0,
                  batch=None, steps=None,
                  eval_every=None, patience=None, lr_decays=None, seeds=2, frames=2, precisions=1, episodes=None, control_shards=6, ablations=1,
                  eval_parallel=4, control_parallel=8, unroll=1, l2=0, mask_input=0, head_s2=0, bf16=0, augment=0, rot_sin=0, decay_best=0,
                  mjx_episodes=3, bench_timeout=300,
                  workers=16, eval_batch=32, control_views=None, mjx=True, extra_gen=(), extra_train=(),
                  extra_control=()),
    "smoke": dict(n1=12, n2=12, n_var=4, n_novel=4, t1=0, t2=0, t3=0, t4=0, train_s=25, chunk_s=0, leave_at=0,
                  batch=2, steps=60,
                  eval_every=20, patience=2, lr_decays=None, seeds=1, frames=1, precisions=1, episodes=3, control_shards=2, ablations=1,
                  eval_parallel=2, control_parallel=2, unroll=1, l2=0, mask_input=0, head_s2=0, bf16=0, augment=0, rot_sin=0, decay_best=0,
                  mjx_episodes=1, bench_timeout=300,
                  workers=2, eval_batch=4, control_views=None, mjx=False,
                  extra_control=("--config.image_size=(64,64)", "--config.max_steps=2"),
                  extra_gen=("--config.camera_ids=(2,6,13,22)", "--config.image_size=(64,64)",
                             "--config.grid_shape=(32,32,16)", "--config.voxel_size=0.02", "--config.n_steps=3"),
                  extra_train=("--config.data.image_size=(64,64)", "--config.data.grid_shape=(32,32,16)",
                               "--config.data.voxel_size=0.02", "--config.train.num_views=2",
                               "--config.eval.num_views=(2,1)", "--config.model.unet2d_features=(8,16)",
                               "--config.model.feat2d=8", "--config.model.feat_view=8", "--config.model.feat=8",
                               "--config.model.dyn_hidden=32", "--config.model.view_features=(16,8)")),
}

# Tables 1-3 and the multi-step errors are measured on test_1obj / test_2obj where they exist: held-out sets of
# t1 / t2 trajectories from the training sets' generator with another seed, all of them test. The training sets'
# own test split is the validation split that selects each run's checkpoint; t1=0 / t2=0 evaluate on it instead.
HELDOUT = ("--config.test_fraction=1.0", "--config.seed=1")
DATASETS = {  # name -> (generator config, size key, extra generator arguments)
    "paper_1obj": ("envs/configs/paper_1obj.py", "n1", ()),
    "paper_2obj": ("envs/configs/paper_2obj.py", "n2", ()),
    "test_1obj": ("envs/configs/paper_1obj.py", "t1", HELDOUT),
    "test_2obj": ("envs/configs/paper_2obj.py", "t2", HELDOUT),
    # more objects than any model was trained on (issue: object count as a shape), held out likewise
    "test_3obj": ("envs/configs/paper_2obj.py", "t3", HELDOUT + ("--config.n_objects=3",)),
    "test_4obj": ("envs/configs/paper_2obj.py", "t4", HELDOUT + ("--config.n_objects=4",)),
    "varfinger": ("envs/configs/varfinger.py", "n_var", ()),
    "novel": ("envs/configs/novel.py", "n_novel", ()),
}


def _run(cmd: list[str], log_path: str, env=None, timeout: float | None = None) -> None:
    """Run one command, teeing to a log; raise with the log's tail on failure (or after `timeout` s)."""
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    t = time.time()
    with open(log_path, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        try:
            p = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"command timed out after {timeout:.0f}s: {' '.join(cmd)}") from None
    dt = time.time() - t
    if p.returncode != 0:
        tail = open(log_path).read()[-3000:]
        raise RuntimeError(f"command failed ({p.returncode}) after {dt:.0f}s: {' '.join(cmd)}\n{tail}")
    print(f"  done in {dt:.0f}s (log {log_path})", flush=True)


def _run_many(jobs: list[tuple[list[str], str]], gpu_share: bool = True, parallel: int = 0,
              stagger: str = "", stagger_s: float = 300.0, retry: bool = False) -> None:
    """Run several commands at once (e.g. several models sharing the one GPU); raise after all end if any failed.

    Each process lets XLA allocate GPU memory on demand (no 75% preallocation), so they fit together.
    `parallel` > 0 runs at most that many at a time (the next starts when one ends): processes that each
    grow a GPU memory pool must not outnumber what the card holds. `stagger`: a line the commands print
    when their compile is done (`experiments.train.FIRST_STEP`); each command then starts only once the
    one started before it has printed it in its log (or ended, or `stagger_s` passed), so no two compile
    at once, and a command whose program an earlier one compiled (another seed) loads it from the
    persistent cache instead of compiling it again. `retry`: the commands that failed run once more after
    all the others ended, a quarter as many at a time (at least one): those that lost the card to their
    neighbours, e.g. GPU memory, then share it with few (commands that resume, as control shards do, keep
    what they finished).
    """
    env = dict(os.environ)
    if gpu_share:   # a lone command too: another stage may share the card (run.sh's control beside eval)
        env.update(XLA_PYTHON_CLIENT_PREALLOCATE="false")
    if len(jobs) <= 1:
        for cmd, log in jobs:
            try:
                _run(cmd, log, env=env)
            except RuntimeError:
                if not retry:
                    raise
                print("  failed; once more", flush=True)
                _run(cmd, log, env=env)
        return
    t = time.time()
    pending, running, failed, n = list(jobs), [], [], len(jobs)

    def start(cmd, log):
        os.makedirs(os.path.dirname(log), exist_ok=True)
        print("$ (parallel) " + " ".join(shlex.quote(c) for c in cmd), flush=True)
        f = open(log, "a")
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        running.append((subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env), f, cmd, log))
        return dict(proc=running[-1][0], log=log, pos=os.path.getsize(log), tail=b"", t0=time.time(), done=not stagger)

    def reap():
        for r in [r for r in running if r[0].poll() is not None]:
            p, f, cmd, log = r
            f.close()
            running.remove(r)
            print(f"  [{p.returncode}] {os.path.basename(log)} after {time.time() - t:.0f}s", flush=True)
            if p.returncode != 0:
                failed.append((cmd, log, f"{' '.join(cmd)}\n{open(log).read()[-2000:]}"))

    def compiled(w) -> bool:   # the last command started printed `stagger` (or ended, or waited long enough)
        if not w["done"]:
            with open(w["log"], "rb") as fh:      # only what it wrote since the last look (and a line's start)
                fh.seek(w["pos"])
                got = fh.read()
            w["pos"] += len(got)
            text, w["tail"] = w["tail"] + got, (w["tail"] + got)[-len(stagger):]
            w["done"] = (stagger.encode() in text or w["proc"].poll() is not None
                         or time.time() - w["t0"] > stagger_s)
        return w["done"]

    def run_all(limit):   # every pending command, at most `limit` at a time (0: all)
        last = None
        while pending or running:
            reap()
            while pending and (not limit or len(running) < limit) and (last is None or compiled(last)):
                last = start(*pending.pop(0))
            if pending or running:
                time.sleep(0.5)

    run_all(parallel)
    if failed and retry:
        k = max(1, (parallel or n) // 4)
        print(f"  {len(failed)} of {n} failed; each once more, {k} at a time", flush=True)
        pending[:], failed[:] = [(cmd, log) for cmd, log, _ in failed], []
        run_all(k)
    if failed:
        raise RuntimeError(f"{len(failed)} of {n} parallel commands failed:\n" + "\n".join(f[2] for f in failed))


def _complete_json(path: str) -> bool:
    """A JSON file whose writer finished (`"complete": true`): a dataset manifest, a control results.json
    or a benchmark's JSON (all written part-way first)."""
    try:
        with open(path) as f:
            return bool(json.load(f).get("complete", False))
    except (OSError, ValueError):
        return False


def _complete_dataset(path: str) -> bool:
    return _complete_json(os.path.join(path, "manifest.json"))


def stage_data(out: str, sc: dict, names, workers: int | None = None) -> None:
    for name in names:
        gen_cfg, key, extra = DATASETS[name]
        path = os.path.join(out, "data", name)
        n = sc.get(key, 0)
        if n is not None and not int(n):
            print(f"data {name}: {key}=0, not made")
            continue
        if _complete_dataset(path):
            print(f"data {name}: complete, skipped")
        else:
            _run([PY, "-m", "envs.generate", "--config", gen_cfg, "--out", path, "--workers", str(workers or sc["workers"]),
                  *([] if n is None else [f"--config.n_trajectories={n}"]), *extra, *sc["extra_gen"]],
                 os.path.join(out, "logs", f"gen_{name}.log"))
        manifest = os.path.join(path, "manifest.json")
        if os.path.isfile(manifest):   # which physics: comparable across machines
            with open(manifest) as f:
                print(f"data {name}: trajectories {json.load(f).get('trajectories_sha256', 'not fingerprinted')[:16]}")


def _train_cfg(n_obj: int) -> str:
    return f"experiments/configs/paper_{n_obj}obj.py"


def _variant_parts(variant: str) -> tuple[str, bool, bool]:
    """(kind, world frame, bf16) of a variant name: "<kind>[_world][_bf16]"."""
    bf16 = variant.endswith("_bf16")
    v = variant[:-len("_bf16")] if bf16 else variant
    world = v.endswith("_world")
    return (v[:-len("_world")] if world else v), world, bf16


def variants(sc: dict, only: str = "") -> list[tuple[str, str, int]]:
    """The trained models of a scale: (variant, kind, seed) for every kind, its world-frame form where
    `frames` = 2 ("<kind>_world", WORLD_KINDS), its bf16-trained form where `precisions` = 2
    ("<kind>_bf16", BF16_KINDS: the accuracy check bf16 training needs), and seeds 0..seeds-1. `only`
    (comma-separated variant names, e.g. "ours,xyz_world") keeps those."""
    names = [n for k in MODELS for n in ([k] + ([f"{k}_world"] if int(sc.get("frames", 1)) > 1 and k in WORLD_KINDS
                                              else [])
                                         + ([f"{k}_bf16"] if int(sc.get("precisions", 1)) > 1 and k in BF16_KINDS
                                            else []))]
    keep = [x for x in only.split(",") if x]
    bad = sorted(set(keep) - set(names))
    if bad:
        raise ConfigError(f"--models: unknown variant(s) {', '.join(bad)}; variants: {','.join(names)}")
    names = [n for n in names if not keep or n in keep]
    return [(n, _variant_parts(n)[0], s) for n in names for s in range(int(sc.get("seeds", 1)))]


def _model_overrides(out: str, sc: dict, n_obj: int, kind: str, world: bool = False, bf16: bool = False) -> list[str]:
    from gphys_jax.model import kind_of
    k = kind_of(kind)
    features = k.rollout_mode == "features"   # the 3D feature kinds: options of their memory, crops and head
    extra = []                 # the paper's world-frame head, and options beyond the paper, from --sizes
    if world:                  # the paper configs work in the push's frame; "<kind>_world" is the paper's form
        extra.append(f"--config.model.{k.push_frame_field}=False")
    if int(sc.get("unroll", 1)) > 1 and features:   # unroll=U: teacher-forced unroll
        extra.append(f"--config.train.unroll={int(sc['unroll'])}")
    if sc.get("l2"):           # l2=1: every model's translation loss squared instead of eq. 1's L1
        extra.append("--config.train.translation_loss=l2")
    if sc.get("mask_input") and k.has_detector:   # mask_input=1: detector's mask into the head
        extra.append("--config.model.dyn_mask_input=True")
    if sc.get("head_s2") and features:   # head_s2=1: the head's first conv at stride 2
        extra.append("--config.model.dyn_strides=(2,2,2,1)")
    if (sc.get("bf16") or bf16) and features:   # bf16=1 or "<kind>_bf16": bf16 compute (params, losses, Adam f32)
        extra.append("--config.model.compute_dtype=bfloat16")
    if sc.get("augment"):      # augment=1: every batch turned by a random quarter turn; 2: by one of the
        # grid's 8 symmetries, mirror images included (gphys_jax.augment)
        extra.append("--config.train.augment=" + ("dihedral" if int(sc["augment"]) == 2 else "quarter_turns"))
    if sc.get("rot_sin"):      # rot_sin=1: every model's rotation term |sin(theta/2)| (losses.motion_terms)
        extra.append("--config.train.rotation_loss=sin")
    if sc.get("decay_best"):   # decay_best=1 (with lr_decays): each decay goes on from the selected checkpoint
        extra.append("--config.train.lr_decay_from=best")
    name = kind + ("_world" if world else "") + ("_bf16" if bf16 else "")
    return [f"--config.model.kind={kind}", f"--config.data.path={os.path.join(out, 'data', f'paper_{n_obj}obj')}",
            f"--config.name=paper_{n_obj}obj_{name}", *extra, *sc["extra_train"]]


def _workdir(out: str, n_obj: int, variant: str, seed: int = 0) -> str:
    return os.path.join(out, "runs", f"{n_obj}obj_{variant}_s{seed}")


def _trained(out: str, n_obj: int, variant: str, seed: int = 0) -> bool:
    return os.path.isfile(os.path.join(_workdir(out, n_obj, variant, seed), "final_metrics.json"))


def train_overrides(sc: dict) -> list[str]:
    """The training config overrides (`--config.KEY=V`) of a scale's TRAIN_SIZES that are set (not None); with
    `eval_every`, a resumable checkpoint as often as validation runs."""
    out = [f"--config.{key}={sc[k]}" for k, key in TRAIN_SIZES.items() if sc.get(k) is not None]
    if sc.get("eval_every") is not None:
        out.append(f"--config.checkpoint.every={sc['eval_every']}")
    return out


def _init_overrides(sc: dict, n_obj: int, variant: str, seed: int) -> list[str]:
    """With --init-from SRC: the run of the same name in SRC/runs starts this one (`train.init_from`, its
    selected parameters, a fresh optimizer) at the training config's learning rate times its
    lr_decay_factor: the plateau's decay, from the selected checkpoint. A ConfigError naming the run when
    SRC lacks it."""
    src = sc.get("init_from", "")
    if not src:
        return []
    run = _workdir(src, n_obj, variant, seed)
    if not os.path.isdir(run):
        raise ConfigError(f"--init-from {src}: no run {os.path.basename(run)} in {os.path.join(src, 'runs')} to "
                          f"start {n_obj}obj {variant} seed {seed} from")
    cfg, _ = cli.load_config_file(_train_cfg(n_obj))
    lr = float(cfg.train.learning_rate) * float(cfg.train.lr_decay_factor)
    return [f"--config.train.init_from={os.path.abspath(run)}", f"--config.train.learning_rate={lr:g}"]


def stage_train(out: str, sc: dict, n_objs=(1,)) -> None:
    """All pending models (of the given settings) train at once on the GPU, each until its validation
    error has not fallen for `patience` evaluations (`eval_every` steps apart) or `steps`, keeping its
    best checkpoint (`experiments.train`'s `eval.select`). `chunk_s` > 0 leaves every run checkpointed
    after that many seconds (the next call resumes it); `train_s` > 0 ends every run after that many
    seconds instead, with its best checkpoint so far (a budget cap: final_metrics.json says how it ended)."""
    jobs = []
    for n_obj in n_objs:
        for variant, kind, seed in variants(sc, sc.get("only", "")):
            wd = _workdir(out, n_obj, variant, seed)
            if _trained(out, n_obj, variant, seed):
                print(f"train {n_obj}obj {variant} seed {seed}: done, skipped")
                continue
            init = _init_overrides(sc, n_obj, variant, seed)
            jobs.append(([PY, "-m", "experiments.train", "--config", _train_cfg(n_obj), "--workdir", wd,
                          *_model_overrides(out, sc, n_obj, *_variant_parts(variant)), f"--config.seed={seed}",
                          f"--config.train.max_seconds={sc['train_s']}", f"--config.train.chunk_seconds={sc['chunk_s']}",
                          f"--config.train.leave_at={sc['leave_at']}",
                          *train_overrides(sc), *init,
                          "--config.eval.num_views=(3,)" if sc.get("name") != "smoke" else "--config.eval.num_views=(2,)",
                          "--config.checkpoint.keep=2",
                          "--config.train.loader_workers=2"],
                         os.path.join(out, "logs", f"train_{n_obj}obj_{variant}_s{seed}.log")))
    from experiments.train import FIRST_STEP
    _run_many(jobs, stagger=FIRST_STEP)   # one compile at a time; a second seed loads the first's program


def _eval_job(out: str, sc: dict, n_obj: int, variant: str, kind: str, seed: int, tag: str, args: list[str]):
    dest = os.path.join(out, "eval", f"{n_obj}obj_{variant}_s{seed}_{tag}")
    if os.path.isfile(os.path.join(dest, "eval.json")):
        print(f"eval {dest}: done, skipped")
        return None
    # no --config.seed: every model is evaluated with the same views of the same examples (paired)
    return ([PY, "-m", "experiments.evaluate", "--config", _train_cfg(n_obj),
             *_model_overrides(out, sc, n_obj, *_variant_parts(variant)),
             "--checkpoint", _workdir(out, n_obj, variant, seed), "--out", dest, "--batch-size", str(sc["eval_batch"]),
             *args], os.path.join(out, "logs", f"eval_{n_obj}obj_{variant}_s{seed}_{tag}.log"))


def stage_eval(out: str, sc: dict, n_objs=(1,)) -> None:
    """Every evaluation (of the given settings) at once (they share the GPU; each is one jitted pass)."""
    from gphys_jax.model import kind_of
    views = "2,1" if sc.get("name") == "smoke" else "3,1"
    jobs = []
    for n_obj in n_objs:
        for variant, kind, seed in variants(sc, sc.get("only", "")):
            if not _trained(out, n_obj, variant, seed):
                print(f"eval {n_obj}obj {variant} seed {seed}: not trained, skipped")
                continue
            held = os.path.join(out, "data", f"test_{n_obj}obj")     # the held-out set, where made (DATASETS)
            data = ["--data", held] if _complete_dataset(held) else []
            # the other object count's held-out set and 3 / 4 objects: a model runs on any count (issue 48's table)
            sets = [name for name in (("novel", "test_2obj") if n_obj == 1 else ("varfinger", "test_1obj"))
                    + ("test_3obj", "test_4obj") if _complete_dataset(os.path.join(out, "data", name))]
            extra = list(data) + (["--extra", ",".join(f"{name}={os.path.join(out, 'data', name)}" for name in sets)]
                                  if sets else [])
            jobs.append(_eval_job(out, sc, n_obj, variant, kind, seed, "gt", ["--views", views, "--boxes", "gt", *extra]))
            if n_obj == 1:  # Table 3: detected boxes (the pose baselines take centres from ours' detector, same seed)
                det = [] if kind_of(kind).has_detector else ["--detector", _workdir(out, 1, "ours", seed)]
                if det and not _trained(out, 1, "ours", seed):
                    continue
                jobs.append(_eval_job(out, sc, n_obj, variant, kind, seed, "detected",
                                      ["--views", views.split(",")[0], "--boxes", "detected", "--multistep=false",
                                       *det, *data]))
    _run_many([j for j in jobs if j is not None], parallel=sc["eval_parallel"], retry=True)


def _shards(n: int, k: int) -> list[tuple[int, int]]:
    """Split episodes 0..n-1 into at most k contiguous (first, count) ranges of near-equal size."""
    k = max(1, min(k, n))
    sizes = [n // k + (i < n % k) for i in range(k)]
    return [(sum(sizes[:i]), sizes[i]) for i in range(k)]


# Table 4's rows: name -> (model kind, extra control flags). Ours plans from what its detector sees in
# `control_views` views (the paper's agent), and from 3 views; its gt-state row is the ablation. The learned
# rows also report success within 2 and 3 cm; MJX (the simulator in the loop) 5 cm only, as continuing its
# episodes would multiply its cost.
REPORT_DISTS = "--config.report_dists=(0.02,0.03)"
CONTROL_ROWS = {"ours": ("ours", [REPORT_DISTS]), "ours_3v": ("ours", ["--config.num_views=3", REPORT_DISTS]),
                "ours_gt": ("ours", ["--config.state=gt", REPORT_DISTS]), "xyz": ("xyz", [REPORT_DISTS]),
                "mjx": ("mjx", [])}


ABLATION_ROWS = ("ours_3v", "ours_gt")   # Table 4's ablation rows, which `--sizes ablations=0` leaves out


def _control_dir(out: str, n_obj: int, setting: str, row: str) -> str:
    """control/<n>obj[_<setting>]_<row>: one Table 4 row's merged results (and its shards)."""
    return os.path.join(out, "control", f"{n_obj}obj_{setting + '_' if setting else ''}{row}")


# Table 4's harder settings (where the 1-object task saturates): goals farther away; two objects of which the
# second must stay where it is (every object within the success distance: pushing one object past the other
# without moving it needs the interaction the models learned). name -> control flags
SETTINGS = {"": [], "far": ["--config.goal_dist=(0.20,0.35)", "--config.setting=goals 20-35 cm"],
            "keep": ["--config.still_objects=1", "--config.success_rule=max",
                     "--config.setting=one kept in place, each object within the distance"]}


def _episodes(sc: dict) -> int:
    """Table 4's episodes per learned row: the scale's `episodes`, or experiments.control's own default."""
    if sc.get("episodes") is not None:
        return int(sc["episodes"])
    from experiments.control import default_config   # imported here: it loads JAX, which the data stages need not
    return int(default_config().episodes)


def stage_control(out: str, sc: dict, n_objs=(1, 2), kinds=("ours", "ours_3v", "ours_gt", "xyz", "mjx"),
                  setting: str = "") -> None:
    """Table 4: closed-loop episodes, each model's episodes split over `control_shards` processes
    (disjoint `first_episode` ranges: the same episodes as one process would run), merged per model
    into control/<n>obj[_<setting>]_<kind>/results.json; then the table of every model run so far
    (control_table). `setting`: a SETTINGS name (a harder task). The shards of a learned model take the
    trained seeds in turn (shard i: the (i mod n)-th of n trained seeds), so Table 4 covers every seed at
    the cost of one, and a scene's episode meets the same seed index in every model."""
    from experiments.control import merge_results
    jobs, parts = [], []
    if not int(sc.get("ablations", 1)):   # ablations=0: only the models' own rows (ours from perception, xyz)
        kinds = tuple(k for k in kinds if k not in ABLATION_ROWS)
    for n_obj in n_objs:
        for kind in kinds:
            d = _control_dir(out, n_obj, setting, kind)
            if os.path.isfile(os.path.join(d, "results.json")):
                print(f"control {n_obj}obj {kind}: done, skipped")
                continue
            if kind == "mjx":
                if not sc["mjx"]:
                    continue
            else:
                variant = CONTROL_ROWS[kind][0]
                seeds = [s for s in range(int(sc.get("seeds", 1))) if _trained(out, n_obj, variant, s)]
                if not seeds:
                    print(f"control {n_obj}obj {kind}: model not trained, skipped")
                    continue
            # MJX compiles a model per episode's object set (~1 min each): fewer episodes for it
            eps = sc["mjx_episodes"] if kind == "mjx" else _episodes(sc)
            shard_dirs = []
            for i, (first, count) in enumerate(_shards(eps, sc["control_shards"])):
                sd = os.path.join(d, f"shard{i}")
                shard_dirs.append(sd)
                if _complete_json(os.path.join(sd, "results.json")):
                    continue
                ck = [] if kind == "mjx" else ["--checkpoint", _workdir(out, n_obj, variant, seeds[i % len(seeds)])]
                jobs.append(([PY, "-m", "experiments.control", "--config", f"experiments/configs/control_{n_obj}obj.py",
                              f"--config.model={CONTROL_ROWS[kind][0]}", *ck, "--out", sd, "--no_progress",
                              f"--config.episodes={count}", f"--config.first_episode={first}",
                              *([] if sc.get("control_views") is None else [f"--config.num_views={sc['control_views']}"]),
                              *sc["extra_control"], *CONTROL_ROWS[kind][1],
                              *SETTINGS[setting]],
                             os.path.join(out, "logs", f"control_{n_obj}obj_{setting + '_' if setting else ''}{kind}_{i}.log")))
            parts.append((d, shard_dirs))
    _run_many(jobs, parallel=sc["control_parallel"], retry=True)
    for d, shard_dirs in parts:
        shards = []
        for sd in shard_dirs:
            with open(os.path.join(sd, "results.json")) as f:
                shards.append(json.load(f))
        write_json_atomic(os.path.join(d, "results.json"), merge_results(shards, d), sort_keys=False)
    for n_obj in n_objs:
        control_table(out, n_obj)


def control_table(out: str, n_obj: int) -> None:
    """control/<n>obj/{table4.md,results.json} from every model's merged results present so far."""
    from experiments.control import merge_results, write_table4
    results = []
    for setting, kind in [(s, k) for s in SETTINGS for k in CONTROL_ROWS]:
        d = _control_dir(out, n_obj, setting, kind)
        f = os.path.join(d, "results.json")
        if os.path.isfile(f):
            with open(f) as fh:
                results.append(json.load(fh))
            continue
        # a stage cut off by its time limit: merge the episodes its shards finished (marked incomplete)
        shards = []
        for sd in sorted(os.listdir(d)) if os.path.isdir(d) else []:
            sf = os.path.join(d, sd, "results.json")
            if os.path.isfile(sf):
                with open(sf) as fh:
                    r = json.load(fh)
                if any(r["episodes"].values()):
                    shards.append(r)
        if shards:
            r = merge_results(shards, d)
            n = sum(a["episodes"] for a in r["aggregate"].values())
            print(f"control {n_obj}obj {kind}: incomplete, {n} episodes so far")
            results.append(r)
    if not results:
        return
    dest = os.path.join(out, "control", f"{n_obj}obj")
    os.makedirs(dest, exist_ok=True)
    print(write_table4(os.path.join(dest, "table4.md"), results))
    write_json_atomic(os.path.join(dest, "results.json"), results, indent=2, sort_keys=False)


def gpu_processes() -> list[str]:
    """Compute processes on the GPU other than this one, as 'pid name' strings; [] without nvidia-smi."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-compute-apps=pid,process_name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    rows = [r.strip() for r in out.splitlines() if r.strip()]
    return [r.replace(",", "") for r in rows if r.split(",")[0].strip() != str(os.getpid())]


def stage_bench(out: str, sc: dict, names=("geometry", "encoder", "train", "train_kinds", "train_unroll", "mpc",
                                           "mjx", "flops")) -> None:
    b = os.path.join(out, "bench")
    d1 = os.path.join(out, "data", "paper_1obj")
    small = ["--small"] if sc.get("name") == "smoke" else []
    # priority order (a call cut at its limit keeps the ones it finished): the owed issue figures first
    jobs = [
        ("train", [PY, "benchmarks/bench_train.py", *small,
                   *([] if small else ["--kinds", "ours", "--batch-sizes", "8,32"]),
                   *(["--data", d1] if _complete_dataset(d1) else []), "--out", f"{b}/train.json"]),
        ("mpc", [PY, "benchmarks/bench_mpc.py", *small, "--repeats", "3", "--out", f"{b}/mpc.json"]),
        ("mjx", [PY, "benchmarks/bench_mjx.py", *(small or ["--batch", "256", "1024", "4096"]),
                 "--out", f"{b}/mjx.json"]),
        ("encoder", [PY, "studies/bench_encoder.py", *small, *([] if small else ["--torch-variants", "default"]),
                     "--out", f"{b}/encoder.json"]),
        # the other kinds at one size (--small's 'train' row above already times every kind)
        ("train_kinds", [PY, "benchmarks/bench_train.py", "--kinds", "ours-depth,xyz,2d-multiview",
                         "--batch-sizes", "32", "--dtypes", "f32", "--out", f"{b}/train_kinds.json"]),
        ("train_unroll", [PY, "benchmarks/bench_train.py", *small, "--kinds", "ours", "--unroll", "1,5",
                          *([] if small else ["--batch-sizes", "8", "--dtypes", "f32"]), "--out", f"{b}/train_unroll.json"]),
        ("geometry", [PY, "benchmarks/bench_geometry.py", *small, "--out", f"{b}/geometry.json"]),
        # FLOPs and, compiled by this machine's backend (the GPU's fusion), each kernel's traffic: no timing
        ("flops", [PY, "benchmarks/flops.py", *(small or ["--backend", "default"]), "--kinds", "ours", "--fused",
                   *(["--dtypes", "f32"] if small else []), "--card", "h100", "--out", f"{b}/flops.json"]),
    ]
    os.makedirs(b, exist_ok=True)
    for name, cmd in jobs:
        if name not in names or _complete_json(f"{b}/{name}.json") or (small and name == "train_kinds"):
            continue
        others = gpu_processes()
        write_json_atomic(f"{b}/{name}.context.json", dict(other_gpu_processes=others,
                          started=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())), indent=None, sort_keys=False)
        if others:
            print(f"bench {name}: WARNING {len(others)} other process(es) on the GPU; its figures are not clean: "
                  + ", ".join(others[:4]), flush=True)
        try:
            _run(cmd, os.path.join(out, "logs", f"bench_{name}.log"), timeout=sc["bench_timeout"])
        except RuntimeError as e:  # one failed benchmark must not cost the others
            print(f"bench {name} FAILED: {str(e).splitlines()[0]}", flush=True)


# (reference A, model B) pairs of the tables: B - A < 0 means B is better
PAIRS = (("xyz", "ours"), ("2d-multiview", "ours"), ("ours-depth", "ours"), ("xyz", "ours-depth"),
         ("2d-multiview", "ours-depth"),
         ("ours_world", "ours"), ("xyz_world", "xyz"), ("2d-multiview_world", "2d-multiview"),
         ("xyz_world", "ours_world"), ("xyz", "2d-multiview"), ("2d-multiview_world", "ours"),
         ("2d-multiview_world", "ours_world"), ("ours", "ours_bf16"))


def _errors(out: str, n_obj: int, variant: str, tag: str) -> list[str]:
    """errors.npz of every seed of `variant` evaluated with `tag` (gt | detected)."""
    d = os.path.join(out, "eval")
    if not os.path.isdir(d):
        return []
    pre = f"{n_obj}obj_{variant}_s"
    return sorted(os.path.join(d, x, "errors.npz") for x in os.listdir(d)
                  if x.startswith(pre) and x.endswith(f"_{tag}") and x[len(pre):-len(tag) - 1].isdigit()
                  and os.path.isfile(os.path.join(d, x, "errors.npz")))


def _single_step_bars(out: str, n_obj: int, names) -> list[dict]:
    """Each variant's single-step position error on the held-out test set with the most views, ground-truth
    boxes: its seed mean, that mean's 95% bootstrap interval over trajectories (`compare.paired` against
    zero: the same resampling as every paired row) and the per-seed means; [] where none is evaluated."""
    from experiments.compare import load, paired, seed_mean
    bars = []
    for v in names:
        paths = _errors(out, n_obj, v, "gt")
        if not paths:
            continue
        A = seed_mean(paths)
        keys = [k for k in A if k.startswith("test|") and k.endswith("|single|trans_mm")]
        if not keys:
            continue
        k = max(keys, key=lambda k: int(k.split("|")[1]))
        r = paired(np.zeros_like(A[k]), A[k], A[k.replace("|trans_mm", "|traj")])
        bars.append(dict(label=v, mean=r["mean_b"], lo=r["lo"], hi=r["hi"], views=int(k.split("|")[1]),
                         seeds=[float(np.mean(load(p)[k])) for p in paths], world=v.endswith("_world")))
    return bars


def _keep_metric(m: str) -> bool:
    return ("single step" in m and ("trans_mm" in m or "rot_deg" in m)) or ("push 5" in m and "trans_mm" in m)


def tables(out: str, n_obj: int) -> str:
    """Markdown of the trained models at one object count: steps each needed, each variant's mean error
    per seed, and the paired 95% intervals of PAIRS (errors averaged over seeds, `compare.compare_groups`);
    written to OUT/report/tables_<n>obj.md (and .json)."""
    from experiments.compare import compare_groups, load, paired, ratio_text, seed_mean, _rows
    lines, rows_json = [f"# {n_obj} object(s): held-out test sets", ""], {}
    runs = os.path.join(out, "runs")
    pre = f"{n_obj}obj_"
    folders = [d[len(pre):] for d in (os.listdir(runs) if os.path.isdir(runs) else []) if d.startswith(pre)]
    trained = sorted((v, int(sd)) for v, _, sd in (f.rpartition("_s") for f in folders) if v and sd.isdigit())
    names = sorted({v for v, _ in trained})              # run folders are <n>obj_<variant>_s<seed>
    lines += ["## Training (validation-selected checkpoints)", "",
              "| model | seed | selected step | steps run | ended by | validation mm |", "|---|---|---|---|---|---|"]
    for v, seed in trained:
        f = os.path.join(_workdir(out, n_obj, v, seed), "final_metrics.json")
        if os.path.isfile(f):
            with open(f) as fh:
                fm = json.load(fh)
            dead = "" if fm.get("learned", True) else ", **did not learn** (zero motion)"
            lines.append(f"| {v} | {seed} | {fm['step']} | {fm.get('steps_run', fm['step'])} | "
                         f"{fm.get('stopped', '?')}{dead} | {fm['trans_mm']:.2f} |")
    for tag in ("gt", "detected"):
        have = {v: _errors(out, n_obj, v, tag) for v in names}
        have = {v: p for v, p in have.items() if p}
        if not have:
            continue
        lines += ["", f"## Boxes: {tag}", "", "| model | metric | per seed | mean |", "|---|---|---|---|"]
        for v, paths in have.items():
            per = [load(p) for p in paths]
            for k in sorted(per[0]):
                if k.count("|") == 3 and k.split("|")[2] == "single" and k.split("|")[3] in ("trans_mm", "rot_deg"):
                    ms = [float(np.mean(r[k])) for r in per if k in r]
                    lines.append(f"| {v} | {k} | {', '.join(f'{m:.2f}' for m in ms)} | {np.mean(ms):.2f} |")
        lines += ["", "| A | B | metric | A | B | B / A [95%] | B - A | 95% interval | seeds |", "|---|---|---|---|---|---|---|---|---|"]
        for a, b in PAIRS:
            if a in have and b in have:
                for r in compare_groups(have[a], have[b]):
                    if _keep_metric(r["metric"]):
                        rows_json.setdefault(tag, []).append(dict(a=a, b=b, **r))
                        lines.append(f"| {a} | {b} | {r['metric']} | {r['mean_a']:.2f} | {r['mean_b']:.2f} | "
                                     f"{ratio_text(r)} | {r['diff']:+.2f} | "
                                     f"[{r['lo']:+.2f}, {r['hi']:+.2f}] | {len(have[a])}, {len(have[b])} |")
        if tag == "gt":   # eqs. 2-4's temporal skip connections against feeding the crops back (every push),
            # and the other rollout variants (the paper's eq.-4 crops, gt masks) after the last push
            for v in ("ours", "ours-depth", "ours_world"):
                if v in have:
                    A = seed_mean(have[v])
                    last = max((A[k].shape[1] for k in A if "|multi|skip_trans_mm" in k), default=0)
                    for m, x, y, t in _rows(A, None):
                        if "skip -> " in m and "trans_mm" in m and ("no skip" in m or f"push {last} " in m):
                            r = paired(x, y, t)
                            rows_json.setdefault("skip", []).append(dict(model=v, metric=m, **r))
                            lines.append(f"| {v} skip | {v} {m.split('-> ')[1]} | {m} | {r['mean_a']:.2f} | {r['mean_b']:.2f} | "
                                         f"{ratio_text(r)} | {r['diff']:+.2f} | "
                                         f"[{r['lo']:+.2f}, {r['hi']:+.2f}] | {len(have[v])} |")
    text = "\n".join(lines) + "\n"
    dest = os.path.join(out, "report")
    os.makedirs(dest, exist_ok=True)
    bars = _single_step_bars(out, n_obj, names)
    if bars:
        from experiments.report import plot_models
        plot_models(bars, os.path.join(dest, f"single_step_{n_obj}obj.png"),
                    f"{n_obj} object(s), held-out test set, {bars[0]['views']} views, ground-truth boxes: mean of "
                    f"the seeds (dots) and its 95% interval (the paired intervals above are tighter)")
        text += f"\n![every model's single-step error](single_step_{n_obj}obj.png)\n"
    write_text_atomic(os.path.join(dest, f"tables_{n_obj}obj.md"), text)
    write_json_atomic(os.path.join(dest, f"tables_{n_obj}obj.json"), rows_json, sort_keys=False)
    return text


def stage_report(out: str, sc: dict) -> None:
    evals = sorted(os.path.join(out, "eval", d) for d in os.listdir(os.path.join(out, "eval"))
                   if os.path.isfile(os.path.join(out, "eval", d, "eval.json"))) if os.path.isdir(
        os.path.join(out, "eval")) else []
    if evals:
        _run([PY, "-m", "experiments.report", "--results", *evals, "--out", os.path.join(out, "report")],
             os.path.join(out, "logs", "report.log"))
    finals = {}
    for d in sorted(os.listdir(os.path.join(out, "runs"))) if os.path.isdir(os.path.join(out, "runs")) else []:
        f = os.path.join(out, "runs", d, "final_metrics.json")
        if os.path.isfile(f):
            with open(f) as fh:
                finals[d] = json.load(fh)
    os.makedirs(os.path.join(out, "report"), exist_ok=True)
    write_json_atomic(os.path.join(out, "report", "final_metrics.json"), finals, indent=2, sort_keys=False)
    for n_obj in (1, 2):
        control_table(out, n_obj)
        tables(out, n_obj)


STAGES = {
    "data1": lambda o, s: stage_data(o, s, ["paper_1obj", "test_1obj"]),
    "data2": lambda o, s: stage_data(o, s, ["paper_2obj", "test_2obj", "varfinger", "novel"]),
    "data1n": lambda o, s: stage_data(o, s, ["paper_1obj", "test_1obj", "novel"]),
    "data_many": lambda o, s: stage_data(o, s, ["test_1obj", "test_2obj", "test_3obj", "test_4obj"]),
    "bench": stage_bench,
    "bench_enc": lambda o, s: stage_bench(o, s, ("geometry", "encoder")),
    "bench_train": lambda o, s: stage_bench(o, s, ("train", "train_kinds", "train_unroll")),
    "bench_sim": lambda o, s: stage_bench(o, s, ("mpc", "mjx")),
    "train1": lambda o, s: stage_train(o, s, (1,)),
    "train2": lambda o, s: stage_train(o, s, (2,)),
    "train": lambda o, s: stage_train(o, s, (1, 2)),
    "eval1": lambda o, s: stage_eval(o, s, (1,)),
    "eval2": lambda o, s: stage_eval(o, s, (2,)),
    "eval": lambda o, s: stage_eval(o, s, (1, 2)),
    "control": stage_control,
    "control1": lambda o, s: stage_control(o, s, (1,), ("ours", "ours_3v", "ours_gt", "xyz")),
    "control2": lambda o, s: stage_control(o, s, (2,), ("ours", "ours_3v", "ours_gt", "xyz")),
    "control_mjx": lambda o, s: stage_control(o, s, (1, 2), ("mjx",)),
    "control1_far": lambda o, s: stage_control(o, s, (1,), ("ours", "xyz"), setting="far"),
    "control2_keep": lambda o, s: stage_control(o, s, (2,), ("ours", "ours_gt", "xyz"), setting="keep"),
    "report": stage_report,
    "tables": lambda o, s: [print(tables(o, n)) for n in (1, 2)],
}


def main(argv) -> None:
    args = {"out": "runs/repro", "stages": ",".join(STAGES), "scale": "paper", "sizes": "", "models": "",
            "init-from": ""}
    it = iter(argv)
    for a in it:
        if not a.startswith("--") or a[2:].split("=")[0] not in args:
            raise ConfigError(f"unknown argument {a!r}; use --out DIR --stages a,b --scale paper|smoke --sizes k=v,... "
                              f"--models v1,v2 --init-from SRC")
        k, _, v = a[2:].partition("=")
        v = v or next(it, "")
        args[k] = f"{args[k]},{v}" if k == "sizes" and args[k] else v   # --sizes twice: both, later wins
    if args["scale"] not in SCALES:
        raise ConfigError(f"--scale must be one of {sorted(SCALES)}, got {args['scale']!r}")
    stages = [s for s in args["stages"].split(",") if s]
    for s in stages:
        if s not in STAGES:
            raise ConfigError(f"unknown stage {s!r}; stages: {', '.join(STAGES)}")
    sc = dict(SCALES[args["scale"]], name=args["scale"], only=args["models"], init_from=args["init-from"])
    if sc["init_from"] and not os.path.isdir(os.path.join(sc["init_from"], "runs")):
        raise ConfigError(f"--init-from {sc['init_from']}: no runs/ folder there (give an earlier --out)")
    int_sizes = [n for n, x in sc.items() if (isinstance(x, int) and not isinstance(x, bool)) or n in CONFIG_SIZES]
    for kv in [x for x in args["sizes"].split(",") if x]:   # e.g. --sizes train_s=90,episodes=24
        k, _, v = kv.partition("=")
        if k not in int_sizes:
            raise ConfigError(f"--sizes: {k!r} is not an integer size; sizes: {', '.join(int_sizes)}")
        try:
            sc[k] = int(v)
        except ValueError:
            raise ConfigError(f"--sizes: {k}={v!r} is not an integer") from None
    chosen = {v for v, _, _ in variants(sc, sc["only"])}   # an unknown --models name fails here, before any stage runs
    given = {kv.partition("=")[0] for kv in args["sizes"].split(",") if kv}
    for size, suffix in (("frames", "_world"), ("precisions", "_bf16")):   # asked for, then left out by --models
        if size in given and int(sc[size]) > 1 and sc["only"] and not any(v.endswith(suffix) for v in chosen):
            raise ConfigError(f"--sizes {size}={sc[size]} adds the '*{suffix}' variants, but --models keeps none of "
                              f"them; name them (e.g. ours{suffix})")
    out = args["out"]
    os.makedirs(out, exist_ok=True)
    # every child shares one persistent XLA cache: a stage rerun after a cut, or a later call on the same
    # machine, loads the compiled programs instead of compiling them again
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.abspath(out), "jax_cache"))
    for s in stages:
        t = time.time()
        print(f"=== stage {s} ({args['scale']}) ===", flush=True)
        STAGES[s](out, sc)
        print(f"=== stage {s} done in {time.time() - t:.0f}s ===", flush=True)


if __name__ == "__main__":
    cli.run_main(main)
