"""The rules that make training right on CUDA and on many ranks, checked on the CPU (issue 32):
collectives on the run's device and one all-reduce per step, no host reads outside the sync
points, RNG states loaded as CPU byte tensors, SIGUSR2 / SIGTERM as a requeue-able
:class:`Preempted`, resume on another number of ranks, micro-batched accumulation, activation
checkpointing, precision resolution and TF32, loader workers and pinned memory."""

import json
import os
import shutil
import signal
import socket
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from factories import sumo_shards
from motionscale.errors import ConfigError, MotionscaleError
from motionscale.train import runtime, trainer
from motionscale.train.checkpoint import RunDirectory
from motionscale.train.config import TrainConfig, from_dict, micro_batch_size
from motionscale.train.trainer import Preempted, train

SYNC_STEPS = (2, 4, 6, 8)  # log_every 2 (validation and checkpoints every 4) over 8 steps


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return sumo_shards(tmp_path_factory.mktemp("gpu_rules_data"), scenarios=16, seed=3)


def tiny(shards, out, **changes) -> TrainConfig:
    base = dict(data=str(shards), out=str(out), layers=1, width=16, batch=4, budget_flops=1e15, max_steps=8,
                peak_lr=3e-3, min_lr=3e-4, warmup_steps=2, log_every=2, eval_every=4, checkpoint_every=4, threads=1)
    return TrainConfig(**{**base, **changes})


def train_losses(run: Path) -> list[tuple[int, float]]:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["train_loss"]) for r in lines if "train_loss" in r]


class Recorder:
    """Wraps ``trainer.train_step``, ``trainer.micro_batches`` and ``torch.distributed``'s
    ``all_reduce`` / ``barrier`` (already patched by the caller) to record, per step, the
    examples of the batch, the collectives issued and where."""

    def __init__(self, run: Path | None = None, signal_at: int = 0, signum: int = signal.SIGUSR2) -> None:
        self.steps = 0  # train_step calls completed
        self.inside = False
        self.batches: dict[int, list[int]] = {}
        self.reduces: list[dict] = []
        self.barriers: list[dict] = []
        self.run, self.signal_at, self.signum = run, signal_at, signum

    def install(self, patch) -> None:
        real_step, real_pieces = trainer.train_step, trainer.micro_batches
        real_reduce, real_barrier = dist.all_reduce, dist.barrier

        def train_step(*args, **kwargs):
            if self.signal_at and self.steps + 1 == self.signal_at:
                os.kill(os.getpid(), self.signum)  # arrives during the step, read at the next sync point
            self.inside = True
            try:
                return real_step(*args, **kwargs)
            finally:
                self.inside = False
                self.steps += 1

        def micro_batches(raw, size):
            self.batches[self.steps] = sorted(raw["example_index"].tolist())
            return real_pieces(raw, size)

        def all_reduce(tensor, *args, **kwargs):
            self.reduces.append({"step": self.steps, "in_step": self.inside, "device": str(tensor.device),
                                 "dtype": str(tensor.dtype), "numel": tensor.numel()})
            return real_reduce(tensor, *args, **kwargs)

        def barrier(*args, **kwargs):
            real_barrier(*args, **kwargs)
            self.barriers.append({"step": self.steps, "summary": bool(self.run and (self.run / "summary.json").exists()),
                                  "checkpoint": bool(self.run and (self.run / "checkpoint.pt").exists())})

        patch(trainer, "train_step", train_step)
        patch(trainer, "micro_batches", micro_batches)
        patch(dist, "all_reduce", all_reduce)
        patch(dist, "barrier", barrier)

    def record(self) -> dict:
        return {"batches": self.batches, "reduces": self.reduces, "barriers": self.barriers}


def _rank_main(rank: int, world: int, port: int, values: dict, resume: bool, signal_at: int, out: str) -> None:
    """One gloo rank of a torchrun-like job (spawned), training ``values`` with a :class:`Recorder`."""
    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
                       "LOCAL_WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    recorder = Recorder(Path(values["out"]), signal_at=signal_at if rank == 0 else 0)
    recorder.install(setattr)
    outcome = "finished"
    try:
        train(from_dict(values), resume=resume, progress=False)
    except Preempted as exc:
        outcome = f"preempted {exc.code} {exc.step}"
    finally:
        Path(out, f"rank{rank}.json").write_text(json.dumps({**recorder.record(), "outcome": outcome}))
        dist.destroy_process_group()


def run_ranks(world: int, config: TrainConfig, out: Path, *, resume: bool = False, signal_at: int = 0) -> list[dict]:
    """Train ``config`` on ``world`` gloo ranks (spawned processes); each rank's record."""
    import torch.multiprocessing as mp

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out.mkdir(parents=True, exist_ok=True)
    mp.start_processes(_rank_main, args=(world, port, config.to_dict(), resume, signal_at, str(out)), nprocs=world,
                       start_method="spawn")
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(world)]


def global_batches(*records: dict) -> dict[int, list[int]]:
    """Step -> the sorted examples of the global batch, over the ranks' records."""
    steps: dict[int, list[int]] = {}
    for record in records:
        for step, examples in record["batches"].items():
            steps.setdefault(int(step), []).extend(examples)
    return {step: sorted(examples) for step, examples in sorted(steps.items())}


@pytest.fixture(scope="module")
def reference(shards, tmp_path_factory):
    """An uninterrupted one-rank run of 8 steps, with its record."""
    run = tmp_path_factory.mktemp("gpu_rules_runs") / "reference"
    with pytest.MonkeyPatch.context() as patch:
        recorder = Recorder(run)
        recorder.install(patch.setattr)
        train(tiny(shards, run), progress=False)
    return run, recorder.record()


@pytest.fixture(scope="module")
def two_ranks_preempted(shards, tmp_path_factory):
    """Two gloo ranks, rank 0 sent SIGUSR2 during step 3: both stop at the sync point of step 4."""
    root = tmp_path_factory.mktemp("gpu_rules_two")
    records = run_ranks(2, tiny(shards, root / "run"), root / "records", signal_at=3)
    return root / "run", records


# -- 1. would crash: collectives on the run's device; RNG states on the CPU ----------------------

def test_one_all_reduce_per_step_on_the_runs_device(two_ranks_preempted):
    _, records = two_ranks_preempted
    for record in records:
        in_steps = [r for r in record["reduces"] if r["in_step"]]
        assert [r["step"] for r in in_steps] == [0, 1, 2, 3]  # one per step, none more
        assert {(r["device"], r["dtype"], r["numel"]) for r in in_steps} == {("cpu", "torch.float64", 5 + 2 * 5)}
        # Outside the steps: the validation pass of step 4 (one reduce), nothing else.
        assert [(r["step"], r["numel"]) for r in record["reduces"] if not r["in_step"]] == [(4, 10)]
        assert {r["device"] for r in record["reduces"]} == {"cpu"}  # the device these ranks run on


def test_host_values_reach_the_device_they_are_reduced_on():
    meta = torch.device("meta")  # a device other than the CPU that needs no GPU
    assert runtime.to_device([1.0, 0.0, 2.5], meta).device == meta
    assert runtime.to_device([1.0], torch.device("cpu")).dtype == torch.float64


def test_checkpoint_rng_states_load_as_cpu_byte_tensors_whatever_map_location(reference, monkeypatch):
    run, _ = reference
    state = RunDirectory(run).load_checkpoint(torch.device("meta"))
    assert state["model"][next(iter(state["model"]))].device.type == "meta"  # the rest goes where asked
    assert state["rng"]["torch"].device.type == "cpu" and state["rng"]["torch"].dtype == torch.uint8
    assert state["rng"]["numpy"]["key"].device.type == "cpu"
    # set_rng_state takes the states wherever they were loaded to.
    runtime.set_rng_state({**state["rng"], "torch": state["rng"]["torch"].clone()})


# -- 2. preemption the way submitit requeues ----------------------------------------------------

@pytest.mark.parametrize("signum", [signal.SIGUSR2, signal.SIGTERM])
def test_sigusr2_and_sigterm_checkpoint_and_raise_preempted(shards, tmp_path, reference, monkeypatch, signum):
    run = tmp_path / "run"
    before = signal.getsignal(signum)
    recorder = Recorder(run, signal_at=3, signum=signum)
    recorder.install(monkeypatch.setattr)
    with pytest.raises(Preempted) as caught:
        train(tiny(shards, run), progress=False)
    assert isinstance(caught.value, SystemExit) and not isinstance(caught.value, Exception)
    assert (caught.value.code, caught.value.signal, caught.value.step) == (128 + signum, signum, 4)
    assert caught.value.run == str(run)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4  # the next sync point's
    assert signal.getsignal(signum) is before  # submitit's handler is back for its requeue
    monkeypatch.undo()
    train(tiny(shards, run), resume=True, progress=False)
    assert train_losses(run) == train_losses(reference[0])


def test_a_stop_on_one_rank_stops_every_rank_after_the_checkpoint(two_ranks_preempted):
    run, records = two_ranks_preempted
    # Rank 0 got SIGUSR2, rank 1 nothing: the reduced flag stops both at step 4, as preempted.
    assert [r["outcome"] for r in records] == [f"preempted {128 + signal.SIGUSR2} 4", f"preempted {128 + signal.SIGTERM} 4"]
    for record in records:
        assert record["barriers"] == [{"step": 4, "summary": False, "checkpoint": True}]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 4


# -- 3. resume on another world size --------------------------------------------------------------

def test_a_run_started_on_two_ranks_resumes_on_one_with_the_same_global_batches(two_ranks_preempted, reference,
                                                                                  tmp_path, monkeypatch):
    started, records = two_ranks_preempted
    run = tmp_path / "run"
    shutil.copytree(started, run)
    recorder = Recorder(run)
    recorder.install(monkeypatch.setattr)
    train(from_dict({**json.loads((run / "config.json").read_text())["train"], "out": str(run)}), resume=True,
          progress=False)
    seen = global_batches(*records)
    seen.update({step + 4: examples for step, examples in global_batches(recorder.record()).items()})
    assert seen == global_batches(reference[1])
    for (step, loss), (ref_step, ref_loss) in zip(train_losses(run), train_losses(reference[0]), strict=True):
        assert step == ref_step and loss == pytest.approx(ref_loss, rel=1e-4)  # float summation order only
    assert json.loads((run / "summary.json").read_text())["miles_observed_seen"] == pytest.approx(
        json.loads((reference[0] / "summary.json").read_text())["miles_observed_seen"], rel=1e-9)


def test_a_run_started_on_one_rank_resumes_on_two_and_waits_for_the_summary(shards, reference, tmp_path,
                                                                            monkeypatch):
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        first = Recorder(run, signal_at=3)
        first.install(patch.setattr)
        with pytest.raises(Preempted):
            train(tiny(shards, run), progress=False)
    records = run_ranks(2, tiny(shards, run), tmp_path / "records", resume=True)
    seen = global_batches(first.record())
    seen.update({step + 4: examples for step, examples in global_batches(*records).items()})
    assert seen == global_batches(reference[1])
    for (_, loss), (_, ref_loss) in zip(train_losses(run), train_losses(reference[0]), strict=True):
        assert loss == pytest.approx(ref_loss, rel=1e-4)
    # The barrier after rank 0's final save: no rank returns before summary.json is written.
    for record in records:
        assert record["outcome"] == "finished" and record["barriers"][-1]["summary"] is True


def test_a_loader_position_moves_between_world_sizes_of_the_same_global_batch(shards):
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader

    opened = open_shards(shards)

    def examples(loader, batches):
        it = iter(loader)
        return [sorted(next(it)["example_index"].tolist()) for _ in range(batches)]

    one = ShardLoader(opened, batch_size=4, seed=7, infinite=True)
    two = [ShardLoader(opened, batch_size=2, seed=7, rank=r, world_size=2, infinite=True) for r in (0, 1)]
    first = [examples(loader, 3) for loader in two]
    one.load_state_dict(two[0].state_dict())  # three global batches in, on one rank now
    reference = ShardLoader(opened, batch_size=4, seed=7, infinite=True)
    assert [sorted(a + b) for a, b in zip(*first)] + examples(one, 2) == examples(reference, 5)
    with pytest.raises(ConfigError, match="global_batch: saved 4, here 6"):
        ShardLoader(opened, batch_size=3, seed=7, world_size=2).load_state_dict(two[0].state_dict())


# -- 4. no host syncs in the step -----------------------------------------------------------------

def test_the_loop_reads_nothing_back_outside_its_sync_points(shards, tmp_path, monkeypatch):
    train_dir = str(Path(trainer.__file__).parent)
    recorder = Recorder()
    recorder.install(monkeypatch.setattr)
    reads: list[tuple[int, str]] = []

    def spy(name):
        real = getattr(torch.Tensor, name)

        def wrapper(self, *args, **kwargs):
            caller = sys._getframe(1).f_code.co_filename
            if caller.startswith(train_dir):
                reads.append((recorder.steps, name))
            return real(self, *args, **kwargs)
        return wrapper

    for name in ("item", "tolist", "__bool__", "__float__", "__int__"):
        monkeypatch.setattr(torch.Tensor, name, spy(name))
    train(tiny(shards, tmp_path / "run"), progress=False)
    assert recorder.steps == 8 and reads
    assert {step for step, _ in reads} <= {0, *SYNC_STEPS}, sorted(set(reads))


def test_a_nan_loss_between_sync_points_keeps_the_last_good_checkpoint(shards, tmp_path, monkeypatch):
    from motionscale.train import step as step_module

    recorder = Recorder()
    recorder.install(monkeypatch.setattr)
    real = step_module.batch_loss_sums

    def poisoned(logits, batch):
        sums = real(logits, batch)
        if recorder.inside and recorder.steps == 5:  # step 5, between the sync points of steps 4 and 6
            sums["all"] = sums["all"] * float("nan")
        return sums

    monkeypatch.setattr(step_module, "batch_loss_sums", poisoned)
    run = tmp_path / "run"
    with pytest.raises(trainer.TrainingDiverged, match="loss is nan at step 5; stopped.*of step 4, is kept"):
        train(tiny(shards, run), progress=False)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 4 and all(torch.isfinite(p).all() for p in state["model"].values())


# -- 5. loaders -------------------------------------------------------------------------------

def test_loader_workers_and_pinned_memory_by_device(shards, monkeypatch):
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader

    cuda, cpu = torch.device("cuda", 0), torch.device("cpu")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    assert (runtime.loader_workers(0, cpu), runtime.loader_workers(0, cuda), runtime.loader_workers(3, cuda)) == (0, 4, 3)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # 8 CPUs shared by 4 ranks
    assert runtime.loader_workers(0, cuda) == 1
    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self: pinned.append(self.shape) or self)
    batch = next(iter(ShardLoader(open_shards(shards), batch_size=2, pin_memory=True)))
    assert len(pinned) == len(batch)  # every tensor of the batch, without workers too


# -- 6. memory: micro-batches and activation checkpointing -----------------------------------

def _model_and_batch(shards):
    from motionscale.model.inputs import model_config_for, modality_names
    from motionscale.model.motionlm import MotionLM
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader

    opened = open_shards(shards)
    example = opened.get(0)
    cfg = model_config_for(example, vocab_size=opened.config.tokens.vocab_size, layers=2, width=32)
    torch.manual_seed(0)
    raw = next(iter(ShardLoader(opened, batch_size=8)))
    return MotionLM(cfg), raw, modality_names(example)


def _one_step(model, raw, modalities, micro):
    from motionscale.model.inputs import to_model_batch
    from motionscale.train.step import micro_batches, train_step

    alone = runtime.Distributed(0, 1, torch.device("cpu"))
    # SGD: the update is the gradient itself (AdamW's first step, g / |g|, magnifies float noise of tiny ones).
    optimizer = torch.optim.SGD(model.parameters(), lr=1.0)
    pieces = [to_model_batch(piece, modalities) for piece in micro_batches(raw, micro)]
    stats = train_step(model, pieces, optimizer, lr=1.0, grad_clip=1.0, precision="fp32", dist_info=alone,
                       host=torch.zeros(1, dtype=torch.float64))
    return stats, {name: p.detach().clone() for name, p in model.named_parameters()}


def test_micro_batched_accumulation_gives_the_full_batch_update(shards):
    import copy

    model, raw, modalities = _model_and_batch(shards)
    full_stats, full = _one_step(copy.deepcopy(model), raw, modalities, 8)
    micro_stats, micro = _one_step(copy.deepcopy(model), raw, modalities, 2)
    assert torch.allclose(full_stats.sums, micro_stats.sums, rtol=1e-6)
    assert float(full_stats.grad_norm) == pytest.approx(float(micro_stats.grad_norm), rel=1e-5)
    for name in full:
        assert torch.allclose(full[name], micro[name], rtol=1e-5, atol=1e-6), name


def test_activation_checkpointing_recomputes_every_layer_with_the_same_gradients(shards, monkeypatch):
    import copy

    import torch.utils.checkpoint

    from motionscale.train.step import checkpoint_activations

    model, raw, modalities = _model_and_batch(shards)
    calls = []
    real = torch.utils.checkpoint.checkpoint
    monkeypatch.setattr(torch.utils.checkpoint, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    recomputed = copy.deepcopy(model)
    checkpoint_activations(recomputed)
    _, stored = _one_step(model, raw, modalities, 8)
    _, replayed = _one_step(recomputed, raw, modalities, 8)
    assert len(calls) == 2 * 2  # each of the 2 encoder and 2 decoder layers, once
    for name in stored:
        assert torch.allclose(stored[name], replayed[name], rtol=1e-5, atol=1e-6), name
    with torch.no_grad():  # evaluation and sampling run the layers as they are
        from motionscale.model.inputs import to_model_batch

        batch = to_model_batch(raw, modalities)
        recomputed(batch.scene, batch.agents, batch.tokens)
    assert len(calls) == 4


def test_micro_batch_is_checked_against_each_ranks_share_and_may_change_on_resume(shards, reference, tmp_path,
                                                                                 monkeypatch):
    with pytest.raises(ConfigError, match="train.micro_batch 3 must divide train.batch 4"):
        TrainConfig(batch=4, micro_batch=3)
    with pytest.raises(ConfigError, match=r"each rank's share of the batch \(4 / 2 ranks = 2\)"):
        micro_batch_size(TrainConfig(batch=4, micro_batch=4), 2)
    assert (micro_batch_size(TrainConfig(batch=8), 2), micro_batch_size(TrainConfig(batch=8, micro_batch=2), 2)) == (4, 2)
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        Recorder(run, signal_at=3).install(patch.setattr)
        with pytest.raises(Preempted):
            train(tiny(shards, run), progress=False)
    train(tiny(shards, run, micro_batch=1, activation_checkpointing=True), resume=True, progress=False)
    for (_, loss), (_, ref_loss) in zip(train_losses(run), train_losses(reference[0]), strict=True):
        assert loss == pytest.approx(ref_loss, rel=1e-4)


# -- 7. precision ------------------------------------------------------------------------------

def test_auto_precision_is_bf16_only_on_gpus_with_native_bf16(monkeypatch):
    cuda, cpu = torch.device("cuda", 0), torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    for capability, native in (((7, 0), False), ((7, 5), False), ((8, 0), True), ((9, 0), True)):
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None, c=capability: c)
        assert runtime.native_bf16(cuda) is native
        assert runtime.resolve_precision("auto", cuda) == ("bf16" if native else "fp32")
    assert runtime.native_bf16(cpu) is False and runtime.resolve_precision("auto", cpu) == "fp32"
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (7, 0))  # a V100
    with pytest.raises(ConfigError, match="train.precision is bf16, but cuda:0 has no native bf16"):
        runtime.resolve_precision("bf16", cuda)
    assert runtime.resolve_precision("bf16", cpu) == "bf16" and runtime.resolve_precision("fp32", cuda) == "fp32"


def test_the_resolved_precision_is_saved_and_a_resume_elsewhere_keeps_it(shards, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    with monkeypatch.context() as patch:  # hardware where auto chooses bf16
        patch.setattr(runtime, "native_bf16", lambda device: True)
        Recorder(run, signal_at=3).install(patch.setattr)
        with pytest.raises(Preempted):
            train(tiny(shards, run), progress=False)
    assert json.loads((run / "config.json").read_text())["train"]["precision"] == "bf16"
    assert torch.load(run / "checkpoint.pt", weights_only=True)["settings"]["train"]["precision"] == "bf16"
    from motionscale.train import step as step_module

    used = []
    monkeypatch.setattr(step_module, "autocast", lambda precision, device: used.append(precision) or
                        runtime.autocast(precision, device))
    capsys.readouterr()
    train(tiny(shards, run), resume=True, progress=False)  # auto given, on hardware where auto is fp32
    assert set(used) == {"bf16"}  # kept, not switched
    assert "keeps its precision bf16 (bf16 when it started); auto would choose fp32 on cpu" in capsys.readouterr().err
    with pytest.raises(MotionscaleError, match="train.precision: checkpoint 'bf16', config.json 'fp32'"):
        train(tiny(shards, run, precision="fp32"), resume=True, progress=False)


def test_bf16_on_a_cpu_without_bf16_hardware_warns_of_its_measured_cost(shards, tmp_path, monkeypatch, capsys):
    for hardware in (False, True):
        monkeypatch.setattr(trainer, "cpu_bf16_hardware", lambda: hardware)
        capsys.readouterr()
        train(tiny(shards, tmp_path / f"run{hardware}", precision="bf16", max_steps=2), progress=False)
        warned = runtime.EMULATED_BF16 in capsys.readouterr().err
        assert warned == (not hardware)
    assert "4x to 24x slower than fp32" in runtime.EMULATED_BF16


def test_tf32_is_enabled_on_cuda_only(monkeypatch):
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    runtime.enable_tf32(torch.device("cpu"))
    assert not torch.backends.cuda.matmul.allow_tf32
    runtime.enable_tf32(torch.device("cuda", 0))
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
