"""What ``train.py`` and ``evaluate.py`` do once Hydra has composed the config."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from . import config, distributed
from .checkpoint import checkpoint_path, load_checkpoint, saved_config, state_misfit, write_json
from .config.validate import GROUPS, validate
from .errors import NonFiniteError, StateMismatchError, UserError
from .exact.evaluation import NumericalError
from .logger import say
from .seeding import seed_everything


#: what Hydra (and our log) put in a run folder before any work: a folder holding only these
#: is removed when the run fails validation, so bad input leaves nothing behind
_BOOKKEEPING = {".hydra", "train.log", "evaluate.log"}
#: when this process started: a checkpoint older than that in the run folder is another run's
_STARTED = time.time()


@contextlib.contextmanager
def user_errors(run_dir: str | None = None):
    """Bad input ends the program with one line on stderr and exit status 2 (1 for NaN, and for
    a device this machine lacks); a run folder it leaves empty is removed."""
    try:
        yield
    except UserError as e:
        # a run that stopped after writing a checkpoint (a cost failing mid-run, a model diverging in
        # the final evaluation) keeps it: say where, on the same line
        kept = os.path.join(run_dir, "checkpoint.pt") if run_dir else None
        # only one this run wrote (a reused hydra.run.dir may hold an earlier run's)
        kept = (f" (the run's last checkpoint is kept: {kept})"
                if kept and os.path.isfile(kept) and os.path.getmtime(kept) >= _STARTED
                and "intact" not in str(e) else "")
        print(f"error: {e}{kept}", file=sys.stderr)
        _remove_if_unused(run_dir)
        sys.exit(getattr(e, "exit_status", 2))
    except (NonFiniteError, NumericalError, distributed.OutOfSyncError) as e:
        # kept in the run's log where the run folder has a story to tell (a curve, a last good
        # checkpoint); a refusal before any work (exact.nmdp: no finite infimum) leaves no folder
        say(f"error: {e}")
        _remove_if_unused(run_dir)
        sys.exit(1)
    except RuntimeError as e:
        text = str(e)
        if not any(m in text for m in ("can't allocate memory", "Cannot allocate memory", "out of memory")):
            raise      # torch's allocator: as MemoryError below
        first = (text.strip().splitlines() or [type(e).__name__])[0].strip()
        say(f"error: out of memory ({first}): make the problem, horizon or number of rollouts smaller")
        _remove_if_unused(run_dir)
        sys.exit(1)
    except MemoryError as e:
        # numpy's and torch's allocators: a problem, horizon or batch too large for this machine
        first = (str(e).strip().splitlines() or [type(e).__name__])[0].strip()
        say(f"error: out of memory ({first}): make the problem, horizon or number of rollouts smaller")
        _remove_if_unused(run_dir)
        sys.exit(1)


def _remove_if_unused(run_dir: str | None) -> None:
    if not run_dir or not os.path.isdir(run_dir) or os.path.realpath(run_dir) == os.path.realpath(os.getcwd()):
        return
    if set(os.listdir(run_dir)) <= _BOOKKEEPING:
        shutil.rmtree(run_dir, ignore_errors=True)
        # and the name folders above it that held only this run (outputs/train/<name>/)
        parent, cwd = os.path.dirname(os.path.abspath(run_dir)), os.path.realpath(os.getcwd())
        for _ in range(3):
            if os.path.realpath(parent) == cwd or not parent.startswith(cwd) or os.listdir(parent):
                break
            os.rmdir(parent)
            parent = os.path.dirname(parent)


def _run_dir() -> str:
    return HydraConfig.get().runtime.output_dir




def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def check_composes(argv: list[str], config_name: str) -> None:
    """Compose the command's config once before Hydra does, so that one Hydra cannot compose (an
    unknown key, a value of the wrong type, an option that does not exist, a problem config whose
    algo settings the chosen algo lacks) ends in one line on stderr, exit status 2, instead of
    Hydra's multi-line report. Flags (``--help``, ``--cfg``, ``-m``) are left to Hydra."""
    if any(a.startswith("-") for a in argv[1:]):
        return
    overrides = [a for a in argv[1:] if ("=" in a or a.startswith("~"))
                 and not _key(a).startswith(("hydra.", "hydra/"))]
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    conf = os.path.join(os.path.dirname(os.path.abspath(argv[0])), "conf")
    if not os.path.isdir(conf):
        return
    try:
        with initialize_config_dir(config_dir=conf, version_base=None):
            compose(config_name, overrides=overrides)
    except Exception as e:      # Hydra's and OmegaConf's composition errors, whatever their class
        print(f"error: {_one_line_composition_error(e, overrides, conf)}", file=sys.stderr)
        sys.exit(2)
    finally:
        GlobalHydra.instance().clear()


def check_writable(argv: list[str], config_name: str) -> None:
    """Refuse, before Hydra makes the run folder and before any work, a run folder that cannot be
    written (a read-only file system, a folder without write permission): Hydra's own attempt
    is an OSError traceback (or 'Unable to configure handler' for a read-only folder that
    exists), and a run that got past it would train and then lose its checkpoint."""
    if any(a in ("-h", "--help", "--hydra-help") or a.startswith("--cfg") for a in argv[1:]):
        return
    sweep = any(a in ("-m", "--multirun") for a in argv[1:])
    key = "hydra.sweep.dir" if sweep else "hydra.run.dir"
    given = [a.split("=", 1)[1] for a in argv[1:] if a.startswith(key + "=")]
    if given:
        target = given[-1]
    else:
        from omegaconf import OmegaConf
        yaml = os.path.join(os.path.dirname(os.path.abspath(argv[0])), "conf", f"{config_name}.yaml")
        try:      # unresolved: ${now:...} has no resolver outside Hydra
            node = OmegaConf.to_container(OmegaConf.load(yaml), resolve=False)
            for part in key.split("."):
                node = node.get(part, {}) if isinstance(node, dict) else {}
        except Exception:        # no conf to read: Hydra will say what is wrong
            return
        target = node if isinstance(node, str) and node else "outputs"
    # the part Hydra's interpolations (${now:...}, ${problem.name}) leave fixed, and of that the
    # deepest folder that exists: what Hydra writes into or creates its folders in
    fixed = os.path.expanduser(target.split("${", 1)[0].strip("'\"")) or "."
    folder = os.path.abspath(fixed)
    while not os.path.isdir(folder):
        if os.path.lexists(folder):
            print(f"error: {key}={target}: {folder} exists and is not a folder", file=sys.stderr)
            sys.exit(2)
        folder = os.path.dirname(folder)
    writable = os.access(folder, os.W_OK | os.X_OK)
    if writable and os.path.isfile(os.path.join(folder, "train.log")):
        writable = os.access(os.path.join(folder, "train.log"), os.W_OK)
    if not writable:
        why = "a read-only file system" if _read_only_fs(folder) else "no write permission"
        print(f"error: cannot write the run folder: {folder} ({why}); give a writable one with "
              f"{key}=...", file=sys.stderr)
        sys.exit(2)


def _read_only_fs(folder: str) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        return False


def _one_line_composition_error(e: BaseException, overrides: list[str], conf: str) -> str:
    import re
    lines = []
    for err in (e, e.__cause__):
        if err is None:
            continue
        text = str(err).split("Config search path:")[0]
        options = re.search(r"Available options in '(\w+)':(.*)", text, re.S)
        if options:          # a missing option: name the ones there are, on the same line
            text = text[:options.start()] + f"options: {', '.join(options.group(2).split())}"
        for ln in text.splitlines():
            ln = ln.strip().rstrip(":")
            if ln and "HYDRA_FULL_ERROR" not in ln and ln not in lines and not ln.startswith("object_type="):
                lines.append(ln)
    msg = "; ".join(lines) or type(e).__name__
    if "override_grammar" in msg:      # Hydra's parser: name the override and how to quote it
        bad = _unparsable(overrides)
        if bad:
            key, _, value = bad.partition("=")
            msg = (f"cannot parse the override {bad!r} ({msg.split('; See ')[0]}): quote a value with special "
                   f"characters, e.g. '{key}=\"{value}\"'")
    # a problem config's algo settings (float32 for pendulum_lmdp) belong to its own algorithm
    m = re.search(r"In 'problem/(\w+)'.*Key '(\w+)' not in '(\w+)'", msg)
    yaml = os.path.join(conf, "problem", f"{m.group(1)}.yaml") if m else ""
    if m and os.path.isfile(yaml):
        with open(yaml) as f:
            default = re.search(r"override /algo:\s*(\w+)", f.read())
        chosen = [o.split("=", 1)[1] for o in overrides if _key(o) == "algo"]
        if default:
            msg = (f"problem={m.group(1)} sets algo.{m.group(2)} for its own algorithm algo={default.group(1)}, "
                   f"which algo={chosen[-1] if chosen else '...'} does not have ({msg})")
    return msg


def _unparsable(overrides: list[str]) -> str | None:
    """The first override Hydra's grammar cannot parse, if one can be found."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    parser = OverridesParser.create()
    for o in overrides:
        try:
            parser.parse_override(o)
        except Exception:
            return o
    return None


def resume_argv(argv: list[str]) -> list[str]:
    """``train.py resume=CKPT [overrides]`` → the checkpoint's own overrides, then the command's.

    Done before Hydra composes the config, so the resumed run is named, configured and saved
    (``.hydra/config.yaml``) as the run it continues, not as the default config. Changing a
    config group is refused: the checkpoint's state belongs to its groups."""
    resume = [a for a in argv[1:] if a.startswith("resume=")]
    if not resume or "," in resume[-1] or any(a in ("-h", "--help", "--hydra-help") for a in argv):
        return argv
    path = resume[-1].split("=", 1)[1]
    if path in ("", "null"):
        return argv
    with user_errors():
        ckpt = load_checkpoint(path)
        new = [a for a in argv[1:] if not a.startswith("-") and "=" in a and not a.startswith("resume=")
               and not _key(a).startswith("hydra.")]
        # naming the checkpoint's own option again is harmless; another one is not
        changed = [o for o in new if _key(o) in GROUPS and o not in ckpt.get("overrides", [])]
        if changed:
            raise UserError(f"resume keeps the checkpoint's config groups; cannot change {', '.join(changed)}")
    mine = {_key(o) for o in new}
    saved = [o for o in ckpt.get("overrides", []) if _key(o) not in mine]
    return [argv[0], *saved, *argv[1:]]


def _check_state_fits(trainer, ckpt: dict, path: str) -> None:
    """Refuse a checkpoint state that ``load_state_dict`` would take but cast or drop (see
    :func:`~nmdp_torch.checkpoint.state_misfit`), naming the entry."""
    found = state_misfit(trainer.state_dict(), ckpt["state"])
    if found:
        raise UserError(f"{path}: damaged checkpoint ({found}; it was edited or written by another trainer or "
                        f"version)")


def _check_restored_finite(trainer, path: str) -> None:
    """A trainer stops before it saves a non-finite parameter, so one read back is damage (an inf
    tilt evaluated as 'the policy never exits')."""
    bad = [name for name, p in trainer.named_parameters() if not bool(torch.isfinite(p).all())]
    if bad:
        raise UserError(f"{path}: damaged checkpoint (non-finite values in {bad[0]}; a trainer never saves them)")


def _check_same_groups(cfg: DictConfig, saved: DictConfig) -> None:
    changed = [f"{g}={cfg[g].name} (checkpoint: {g}={saved[g].name})" for g in GROUPS
               if str(config.value(cfg[g].name)) != str(config.value(saved[g].name))]
    if changed:
        raise UserError(f"resume keeps the checkpoint's config groups; cannot change {', '.join(changed)}")


def _absolute(value):
    """A user file named relative to the working directory (``path/model.xml``, ``costs.py:fn``),
    made absolute, so that the checkpoint evaluates and resumes from any directory; shipped names
    and ``package.module:fn`` are left as they are."""
    if not isinstance(value, str) or not value:
        return value
    head, colon, fn = value.rpartition(":")
    if colon and head.endswith(".py") and os.path.isfile(head) and not os.path.isabs(head):
        return f"{os.path.abspath(head)}:{fn}"
    if (not os.path.isabs(value) and os.path.isfile(value)
            and (os.sep in value or os.path.splitext(value)[1])):
        return os.path.abspath(value)
    return value


def _absolute_user_files(cfg: DictConfig, overrides: list[str]) -> list[str]:
    """cfg.problem's file names made absolute in place; the overrides likewise (they are what a
    resumed run is composed from)."""
    for key, value in cfg.problem.items():
        new = _absolute(value)
        if new != value:
            cfg.problem[key] = new
    out = []
    for o in overrides:
        key, eq, value = o.partition("=")
        out.append(f"{key}={_absolute(value)}" if eq and key.lstrip("+~").startswith("problem.") else o)
    return out


def _setup(cfg: DictConfig) -> None:
    torch.set_num_threads(max(1, int(cfg.num_threads)))
    seed_everything(int(cfg.seed))


#: the open train.log whose lock this process holds (released when the process ends, however)
_LOCK = None


def _lock_run_dir(run_dir: str) -> None:
    """One train.py per run folder: a second one (two resumes into the same hydra.run.dir) would
    interleave its checkpoints and TensorBoard events with the first's. The lock is an flock on
    the folder's train.log, which the kernel releases when the process ends, killed or not."""
    global _LOCK
    import fcntl
    if os.environ.get("RANK", "0") != "0":     # torchrun: rank 0 writes the run folder
        return
    try:
        f = open(os.path.join(run_dir, "train.log"), "a")
    except OSError:
        return                  # no train.log to lock: the writes themselves will say why
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise UserError(f"another train.py is running in {run_dir} (it holds the lock on its train.log): "
                        f"wait for it to end, or give this run another hydra.run.dir") from None
    _LOCK = f


def run_train(cfg: DictConfig) -> dict:
    from .trainers import build_trainer
    from .trainers.base import report

    run_dir = _run_dir()
    with user_errors():          # not run_dir: it is the other run's, which must be left as it is
        _lock_run_dir(run_dir)
    with user_errors(run_dir):
        validate(cfg)                              # every range, before any work
        distributed.init()
        # one run folder: each rank's Hydra named its own by its clock; rank 0's is the run's
        main_dir = distributed.broadcast_from_main(run_dir)
        if main_dir != run_dir:
            _remove_if_unused(run_dir)
            run_dir = main_dir
        ckpt = None
        # train.py put the checkpoint's overrides first (resume_argv), so cfg is the resumed run's
        overrides = [o for o in HydraConfig.get().overrides.task if not o.startswith("resume=")]
        overrides = _absolute_user_files(cfg, overrides)
        resume = checkpoint_path(cfg.resume) if cfg.resume else None      # a run folder: its checkpoint.pt
        if resume:
            ckpt = load_checkpoint(resume)
            _check_same_groups(cfg, OmegaConf.create(ckpt["config"]))
        _setup(cfg)
        trainer = build_trainer(cfg, run_dir)      # builds and validates the problem
        trainer.overrides = overrides
        if ckpt is not None:
            trainer.check_resumable(ckpt)
            _check_state_fits(trainer, ckpt, resume)
            try:
                trainer.restore(ckpt)
            except StateMismatchError as e:
                # the command's own settings changed what the state's shapes depend on
                changed = [o for o in overrides if o not in ckpt.get("overrides", [])
                           and not _key(o).startswith(("algo.iterations", "algo.env_steps"))]
                if not changed:
                    raise
                raise UserError(f"resume with {' '.join(changed)}: the checkpoint's state does not fit the "
                                f"trainer these settings build ({e.detail}); a resumed run keeps the settings its "
                                f"state was built with (the model, the policy's size): drop the ones that "
                                f"change it") from None
            _check_restored_finite(trainer, resume)
            trainer.resumed_from = resume
        else:
            trainer.start_fresh()                  # e.g. algo.init_policy: refused before the run starts
            trainer.started_fresh = True
        if distributed.is_main():
            say(f"run dir: {run_dir}")
            if ckpt is not None:
                say(f"resumed from {resume} at iteration {trainer.iteration}")
        metrics = trainer.fit()
        report(trainer, metrics)
        return metrics


def run_evaluate(cfg: DictConfig) -> dict:
    from .trainers import build_trainer

    with user_errors(_run_dir()):
        validate(cfg)
        path = checkpoint_path(cfg.checkpoint)      # a run folder: its checkpoint.pt
        ckpt = load_checkpoint(path)
        train_cfg = saved_config(ckpt, checkpoint_path(path))    # typed and range-checked, as train.py's
        train_cfg.device = cfg.device              # evaluate.py's device, checked by the trainer
        torch.set_num_threads(max(1, int(cfg.num_threads)))
        seed_everything(int(cfg.seed))
        out_dir = _run_dir()
        trainer = build_trainer(train_cfg, out_dir)
        _check_state_fits(trainer, ckpt, checkpoint_path(path))
        trainer.restore(ckpt)
        _check_restored_finite(trainer, checkpoint_path(path))
        metrics = trainer.evaluate(cfg, out_dir)
        metrics = {"checkpoint": os.path.abspath(path), "iteration": trainer.iteration, **metrics}
        path = os.path.join(out_dir, "metrics.json")
        write_json(path, metrics)
        for k, v in metrics.items():
            if isinstance(v, (int, float)):
                say(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}")
        say(f"metrics: {path}")
        for f in sorted(os.listdir(out_dir)):
            if f.endswith((".png", ".gif", ".mp4")):
                say(f"figure:  {os.path.join(out_dir, f)}")
        return metrics
