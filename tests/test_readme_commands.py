"""Every command line of the README runs, as written, through its installed console script.

The lines are read from the README's ``bash`` blocks (each line that starts with ``yoloz-``), so a
line added there is run here too. Only the placeholders change: ``runs/train/<run>/best.ckpt``,
``path/to/...`` and the report folders become files made by the fixtures below (`PLACEHOLDERS`);
a placeholder without a file is a failure. Every command runs from a temporary folder, and after
each test the repository shows no new ``git status`` entry and no new run folder
(`repository_state`).

The whole file is in the ``slow`` tier (``pytest -m slow``): its compose-and-run part takes
about two minutes on the 2-core CPU, which the default suite's time budget has no room for.
The compose-and-run part: a ``yoloz-train`` line composes (``--cfg all``), and the composed
config holds what the line asks for. Hydra refuses ``--cfg`` together with ``--multirun``, so a
sweep line is composed through the command as its first job, and each of its jobs (Hydra's own
split of the command line and the sweeper's params) with Hydra's compose API. The other
commands run on a tiny trained checkpoint. The training part: the ``yoloz-train`` lines train,
with a tiny budget appended (`budget`), sweeps with all their jobs.
"""

from __future__ import annotations

import glob
import importlib.util
import itertools
import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import torch
import yaml
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^\s*```\s*(\S*)")
#: A shell comment: from a ``#`` that starts a word to the end of the line.
COMMENT = re.compile(r"(?:^|\s)#(.*)$")
MULTIRUN_FLAGS = ("-m", "--multirun")
#: Keys whose presence on a ``yoloz-train`` line stops the machine-sized quickstart.
NOT_QUICKSTART = ("experiment", "hparams_search", "resume")
#: The quickstart the README promises per machine: experiment, model, image size and epochs
#: (None: not stated).
QUICKSTART = {
    "cpu": ("quickstart_cpu", "yoloz_n", 256, 36),
    "gpu": ("quickstart_gpu", "yoloz_s", 640, None),
}
#: A README comment stating how many jobs a sweep line runs (``# ..., 16 jobs``).
JOB_COUNT = re.compile(r"\b(\d+) jobs\b")
#: A word that still names a placeholder after `substitute` (no file stands for it).
UNRESOLVED = re.compile(r"<[^>]+>|(^|[=/])path/to/")
#: README placeholders: each README word (or ``key=`` value) equal to one becomes the file of
#: the `files` fixture under the same name.
PLACEHOLDERS = (
    "runs/train/<run>/best.ckpt",
    "path/to/images_or_video",
    "path/to/data.yaml",
    "reports/cpu_study/runs",
    "reports/cpu_study",
)
#: What a README line needs beyond the package (the ``sweeps`` and ``export`` extras, which the
#: README installs): a word of the line -> the module. Without it the line is skipped, as the
#: sweep and runtime tests skip.
REQUIRES = {
    "hydra/launcher=parallel": "hydra_plugins.hydra_joblib_launcher",
    "yoloz-export": "onnx",
}
#: The repository's git-ignored folders that a command run from the repository writes into
#: (run, sweep and export folders, Lightning's logs), which ``git status`` does not show.
IGNORED_OUTPUTS = (
    "runs/train",
    "runs/test",
    "runs/detect",
    "runs/export",
    "outputs",
    "multirun",
    "lightning_logs",
)
#: The study's run folders: the CPU study adds its finished runs here while it goes on, so
#: `repository_state` leaves them out; no command is given a path into it (the report reads a
#: copy).
STUDY_RUNS = ROOT / "reports" / "cpu_study" / "runs"
COMPOSE_TIMEOUT = 180
RUN_TIMEOUT = 300
TRAIN_TIMEOUT = 1800


class Command(NamedTuple):
    """A README command line: its words (program first) and its trailing comment."""

    words: tuple[str, ...]
    comment: str

    @property
    def program(self) -> str:
        return self.words[0]

    def __str__(self) -> str:
        return " ".join(self.words)


def readme_commands(text: str) -> list[Command]:
    """The ``yoloz-`` lines of the ``bash`` blocks of a Markdown text, comments split off.

    A line ending in a backslash continues on the next one, as in the shell.
    """
    commands: list[Command] = []
    language: str | None = None  # inside a fenced block: its language ("" for none)
    pending = ""
    for raw in text.splitlines():
        fence = FENCE.match(raw)
        if fence:
            language = fence.group(1) if language is None else None
            continue
        if language != "bash":
            continue
        line = pending + raw.strip()
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        words = shlex.split(line, comments=True)
        if words and words[0].startswith("yoloz-"):
            comment = COMMENT.search(line)
            commands.append(Command(tuple(words), comment.group(1).strip() if comment else ""))
    return commands


COMMANDS = readme_commands(README.read_text(encoding="utf-8"))
TRAIN = [c for c in COMMANDS if c.program == "yoloz-train"]
OTHERS = [c for c in COMMANDS if c.program != "yoloz-train"]


def requirements(command: Command) -> list[pytest.MarkDecorator]:
    """A skip mark for each missing module that the command needs (`REQUIRES`)."""
    return [
        pytest.mark.skipif(
            importlib.util.find_spec(module) is None,
            reason=f"{module} missing: pip install -e '.[dev,sweeps,export]'",
        )
        for word, module in REQUIRES.items()
        if word in command.words
    ]


def cases(commands: Sequence[Command]) -> list[Any]:
    """The commands as pytest parameters, named by their line."""
    return [pytest.param(c, id=str(c), marks=requirements(c)) for c in commands]


# ------------------------------------------------------------------------------ helpers


def substitute(words: Sequence[str], files: dict[str, Path]) -> list[str]:
    """The words with each placeholder (a whole word or a ``key=`` value) replaced by its file.

    Raises:
        AssertionError: If a word still names a placeholder without a file.
    """
    out = []
    for word in words:
        key, sep, value = word.partition("=")
        if sep and not word.startswith("-") and value in files:
            word = f"{key}={files[value]}"
        elif word in files:
            word = str(files[word])
        assert not UNRESOLVED.search(word), f"{word}: a README placeholder with no file here"
        out.append(word)
    return out


def run(words: Sequence[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    """Runs a command line through the console script installed on PATH.

    With one intra-op thread: beside other work on a small machine, PyTorch's threads wait on
    each other for the busy cores (a 64 px yolov5_n forward took 20 ms on one thread and 400 ms
    on two of a loaded 2-core CPU).
    """
    program = shutil.which(words[0])
    assert program is not None, f"{words[0]}: console script not installed (pip install -e .)"
    env = {k: v for k, v in os.environ.items() if k != "YOLOZ_TRACEBACK"}
    return subprocess.run(
        [program, *words[1:]],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env={**env, "OMP_NUM_THREADS": "1"},
    )


def ran(done: subprocess.CompletedProcess[str]) -> str:
    """The end of a finished command's output, for an assertion message."""
    return f"status {done.returncode}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"


def parse(arguments: Sequence[str]) -> list[Override]:
    """The overrides of a command line (its flags left out), parsed by Hydra's parser."""
    return OverridesParser.create().parse_overrides([a for a in arguments if not a.startswith("-")])


def first_job(arguments: Sequence[str]) -> list[str]:
    """A sweep line as its first job: no ``--multirun``, each swept key at its first value."""
    out = []
    for word in arguments:
        if word in MULTIRUN_FLAGS:
            continue
        if not word.startswith("-"):
            (override,) = parse([word])
            if override.is_sweep_override():
                word = f"{override.get_key_element()}={next(override.sweep_string_iterator())}"
        out.append(word)
    return out


def is_sweep(arguments: Sequence[str], cfg: dict[str, Any]) -> bool:
    """Whether a line runs a multirun: ``--multirun``, or a config that sets Hydra's mode."""
    return any(a in MULTIRUN_FLAGS for a in arguments) or cfg["hydra"]["mode"] == "MULTIRUN"


def sweep_jobs(arguments: Sequence[str], cfg: dict[str, Any]) -> list[list[str]]:
    """The overrides of each job of a sweep line, split as Hydra's basic sweeper splits them.

    Args:
        arguments: The line's arguments.
        cfg: A config the line composes (``--cfg all``): its sweeper and the sweeper's params.
    """
    sweeper = cfg["hydra"]["sweeper"]
    assert sweeper["_target_"].endswith("BasicSweeper"), f"no job list for {sweeper['_target_']}"
    params = [f"{key}={value}" for key, value in (sweeper.get("params") or {}).items()]
    task = [a for a in arguments if not a.startswith(("-", "hydra.", "hydra/", "+hydra"))]
    (batch,) = BasicSweeper.split_arguments(parse([*params, *task]), None)
    return batch


def machine() -> str:
    """``gpu`` where a CUDA device is present (it picks the quickstart), else ``cpu``."""
    return "gpu" if torch.cuda.is_available() else "cpu"


def compose_train(arguments: Sequence[str]) -> dict[str, Any]:
    """The training config (Hydra node included) of a job, composed in this process.

    The arguments pass through what ``yoloz-train`` makes of a command line first
    (`yoloz.tasks.api.train_overrides`: ``data=<file>``, the quickstart).
    """
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from yoloz.config import VERSION_BASE, register_resolvers
    from yoloz.schema import CONFIG_MODULE
    from yoloz.tasks.api import train_overrides

    register_resolvers()
    overrides, _ = train_overrides(arguments, machine() == "gpu")
    with initialize_config_module(CONFIG_MODULE, version_base=VERSION_BASE):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    return OmegaConf.to_container(cfg, resolve=False, enum_to_str=True)


def lookup(cfg: dict[str, Any], key: str) -> Any:
    """The value at a dotted key of a plain config."""
    node: Any = cfg
    for part in key.split("."):
        assert isinstance(node, dict) and part in node, f"the composed config has no {key}"
        node = node[part]
    return node


def expected(arguments: Sequence[str], cfg: dict[str, Any]) -> Iterator[tuple[str, Any, Any]]:
    """``(what, asked, composed)`` for each override of a line (no sweeps left).

    A group's option is read from Hydra's ``hydra.runtime.choices``, a value from its key;
    ``data=<file>.yaml`` stands for ``data=yolo data.path=<absolute file>`` (README,
    Configuration).
    """
    choices = cfg["hydra"]["runtime"]["choices"]
    for override in parse(arguments):
        key, value = override.key_or_group, override.value()
        if override.package is not None:
            key = f"{key}@{override.package}"
        if key == "data" and str(value).endswith((".yaml", ".yml")):
            yield "data", "yolo", choices["data"]
            yield "data.path", str(Path(value).resolve()), lookup(cfg, "data.path")
        elif key in choices:
            yield key, value, choices[key]
        else:
            yield key, value, lookup(cfg, key)


def assert_composed(arguments: Sequence[str], cfg: dict[str, Any]) -> None:
    """The composed config holds every option and value the line asks for, and the quickstart
    when the line names none of `NOT_QUICKSTART`."""
    for what, asked, composed in expected(arguments, cfg):
        assert composed == asked, f"{what}: the line asks for {asked!r}, composed {composed!r}"
    keys = {o.key_or_group for o in parse(arguments)}
    if keys & set(NOT_QUICKSTART):
        return
    experiment, model, img_size, epochs = QUICKSTART[machine()]
    chosen = cfg["hydra"]["runtime"]["choices"]["experiment"]
    assert chosen == experiment, f"a line without {NOT_QUICKSTART} composes {chosen}"
    if "model" not in keys:
        assert cfg["hydra"]["runtime"]["choices"]["model"] == model
    if "img_size" not in keys:
        assert cfg["img_size"] == img_size
    if epochs is not None and "trainer.max_epochs" not in keys:
        assert cfg["trainer"]["max_epochs"] == epochs


def repository_state() -> set[str]:
    """What a write into the repository would change: ``git status --porcelain`` entries, and
    the entries of `IGNORED_OUTPUTS`, which git does not show."""
    state = {
        f"{folder}/{entry.name}"
        for folder in IGNORED_OUTPUTS
        if (ROOT / folder).is_dir()
        for entry in (ROOT / folder).iterdir()
    }
    state |= {folder for folder in IGNORED_OUTPUTS if (ROOT / folder).exists()}
    if shutil.which("git") is not None and (ROOT / ".git").exists():
        exclude = f":(exclude){STUDY_RUNS.relative_to(ROOT)}"
        status = subprocess.run(
            ["git", "status", "--porcelain", "--", ".", exclude],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout
        state |= {f"git status: {line}" for line in status.splitlines()}
    return state


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(autouse=True)
def _repository_untouched() -> Iterator[None]:
    """No command writes into the repository: `repository_state` has no entry it did not have
    before (an entry that goes away is a commit made meanwhile, not a command's doing)."""
    before = repository_state()
    yield
    new = sorted(repository_state() - before)
    assert new == [], f"the repository changed during the test: {new}"


@pytest.fixture(scope="module")
def files(tmp_path_factory, trained_run) -> dict[str, Path]:
    """A file for each of `PLACEHOLDERS`.

    The trained checkpoint is a copy of ``trained_run``'s in ``runs/train/<run>/`` (an export
    goes beside it); the dataset is 12 synthetic cone images in YOLO format; the images are two
    of them; the report reads a copy of the committed study runs and writes a new folder.
    """
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    root = tmp_path_factory.mktemp("readme")
    run_dir = root / "runs" / "train" / trained_run.name
    run_dir.mkdir(parents=True)
    for name in ("best.ckpt", "config.yaml"):
        shutil.copy2(trained_run / name, run_dir / name)
    data_yaml = generate_dataset(
        root / "data", SyntheticConfig(num_images=12, width=320, height=192, seed=7), 1, False
    )
    images = root / "images"
    images.mkdir()
    for image in sorted((root / "data" / "images" / "train").glob("*.jpg"))[:2]:
        shutil.copy2(image, images / image.name)
    return {
        "runs/train/<run>/best.ckpt": run_dir / "best.ckpt",
        "path/to/images_or_video": images,
        "path/to/data.yaml": data_yaml,
        "reports/cpu_study/runs": shutil.copytree(STUDY_RUNS, root / "study_runs"),
        "reports/cpu_study": root / "report",
    }


# ------------------------------------------------------------------------------ the lines


def test_the_readme_lines_are_found_and_every_placeholder_is_one_of_them():
    programs = {c.program for c in COMMANDS}
    scripts = {"yoloz-train", "yoloz-test", "yoloz-detect", "yoloz-export", "yoloz-report"}
    assert programs == scripts  # each console script has a README line, and no other program
    words = {w.partition("=")[2] or w for c in COMMANDS for w in c.words}
    assert set(PLACEHOLDERS) <= words, set(PLACEHOLDERS) - words


def test_commands_are_read_from_bash_blocks_only_with_comments_and_continuations():
    text = "\n".join(
        [
            "```bash",
            "pip install x",
            "yoloz-train a=1 b=[2,3]   # one, 2 jobs",
            "yoloz-test ckpt=x \\",
            "  img_size=320",
            "```",
            "```python",
            "yoloz-detect no=1",
            "```",
            "yoloz-export outside=1",
        ]
    )
    assert readme_commands(text) == [
        Command(("yoloz-train", "a=1", "b=[2,3]"), "one, 2 jobs"),
        Command(("yoloz-test", "ckpt=x", "img_size=320"), ""),
    ]


def test_a_placeholder_without_a_file_fails(tmp_path):
    files = {"path/to/data.yaml": tmp_path / "data.yaml"}
    assert substitute(["data=path/to/data.yaml"], files) == [f"data={tmp_path / 'data.yaml'}"]
    with pytest.raises(AssertionError, match="a README placeholder with no file"):
        substitute(["source=path/to/street.mp4"], files)
    with pytest.raises(AssertionError, match="a README placeholder with no file"):
        substitute(["ckpt=runs/train/<run>/last.ckpt"], files)


@pytest.mark.parametrize("command", cases(TRAIN))
def test_a_train_line_composes_what_it_asks_for(command, files, tmp_path):
    arguments = substitute(command.words[1:], files)
    job = first_job(arguments)
    done = run([command.program, *job, "--cfg", "all"], tmp_path, COMPOSE_TIMEOUT)
    assert done.returncode == 0, ran(done)
    cfg = yaml.safe_load(done.stdout)
    assert_composed(job, cfg)
    if not {o.key_or_group for o in parse(job)} & set(NOT_QUICKSTART):
        assert f"so the quickstart: experiment={QUICKSTART[machine()][0]}" in done.stderr
    assert not list(tmp_path.iterdir())  # composing makes no run folder

    if not is_sweep(arguments, cfg):
        assert not JOB_COUNT.search(command.comment)
        return
    jobs = sweep_jobs(arguments, cfg)
    assert len(jobs) > 1
    claim = JOB_COUNT.search(command.comment)
    if claim:
        assert len(jobs) == int(claim.group(1)), f"the README says {command.comment!r}"
    hydra_words = [a for a in job if a.startswith(("hydra.", "hydra/"))]
    for overrides in jobs:
        assert_composed(overrides, compose_train([*overrides, *hydra_words]))


#: What each command leaves in its folder (``cwd``) or beside its placeholders: proof that it
#: did its work. A command without an entry fails its test until it has one.
OUTPUTS = {
    "yoloz-test": ("{cwd}/runs/test/*/results.json", "{cwd}/runs/test/*/predictions.json"),
    "yoloz-detect": ("{cwd}/runs/detect/*/*.jpg",),
    "yoloz-export": ("{ckpt_dir}/best_onnx/model.onnx", "{ckpt_dir}/best_onnx/metadata.yaml"),
    "yoloz-report": ("{report}/report.md", "{report}/summary.csv"),
}


@pytest.mark.parametrize("command", cases(OTHERS))
def test_a_command_line_runs_on_the_tiny_checkpoint(command, files, tmp_path):
    assert command.program in OUTPUTS, f"{command.program}: no expected outputs in OUTPUTS"
    done = run(substitute(command.words, files), tmp_path, RUN_TIMEOUT)
    assert done.returncode == 0, ran(done)
    assert "Traceback" not in done.stderr, ran(done)
    where = {
        "cwd": tmp_path,
        "ckpt_dir": files["runs/train/<run>/best.ckpt"].parent,
        "report": files["reports/cpu_study"],
    }
    for pattern in OUTPUTS[command.program]:
        path = pattern.format(**where)
        assert glob.glob(path), f"{command.program} wrote no {path}\n{ran(done)}"


# ------------------------------------------------------------------------------ training


def budget(arguments: Sequence[str], tiny: Sequence[str]) -> list[str]:
    """The tiny budget appended to a training line.

    ``tiny`` (`TINY_OVERRIDES`) without its model (the line's or the quickstart's stays), 16
    small synthetic images unless the line names a data file, one epoch of one batch, 2 latency
    images; a key that the line sets keeps the line's value.
    """
    values = {o.key_or_group: o.value() for o in parse(arguments)}
    data_file = str(values.get("data", "")).endswith((".yaml", ".yml"))
    extra = [o for o in tiny if not o.startswith("model=")]
    extra += [
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=1",
        "latency.num_images=2",
        "latency.warmup=1",
    ]
    if not data_file:
        extra += [
            "data.synthetic.num_images=16",
            "data.synthetic.width=320",
            "data.synthetic.height=192",
        ]
    return [o for o in extra if o.partition("=")[0].lstrip("+") not in values]


def cpu_sized(arguments: Sequence[str]) -> list[str]:
    """The line with more devices than present brought down to 2 CPU processes.

    ``trainer=ddp trainer.devices=4`` on a machine without 4 GPUs: 4 DDP processes of the
    model on a 2-core CPU take too long; 2 CPU processes (gloo) run the same DDP path.
    """
    out = list(arguments)
    for i, word in enumerate(out):
        key, _, value = word.partition("=")
        if key == "trainer.devices" and value.isdigit() and int(value) > torch.cuda.device_count():
            out[i] = f"trainer.devices={min(int(value), 2)}"
            if torch.cuda.device_count() < 2:
                out += ["trainer.accelerator=cpu", "trainer.precision=32-true"]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("command", cases(TRAIN))
def test_a_train_line_trains(command, files, tiny_overrides, tmp_path):
    arguments = cpu_sized(substitute(command.words[1:], files))
    sweep_dir, run_dir = tmp_path / "sweep", tmp_path / "run"
    hydra_dirs = [f"hydra.run.dir={run_dir}", f"hydra.sweep.dir={sweep_dir}"]
    done = run(
        [command.program, *arguments, *budget(arguments, tiny_overrides), *hydra_dirs],
        tmp_path,
        TRAIN_TIMEOUT,
    )
    assert done.returncode == 0, ran(done)
    cfg = compose_train([*first_job(arguments), *hydra_dirs])
    if not is_sweep(arguments, cfg):
        assert (run_dir / "results.json").is_file() and (run_dir / "best.ckpt").is_file(), ran(done)
        assert not sweep_dir.exists()
        return
    jobs = sweep_jobs(arguments, cfg)
    folders = sorted(int(p.name) for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit())
    assert folders == list(range(len(jobs))), ran(done)
    assert not (sweep_dir / "failed.json").exists(), (sweep_dir / "failed.json").read_text()
    for i, overrides in enumerate(jobs):
        assert (sweep_dir / str(i) / "results.json").is_file(), f"job {i}: {overrides}"
        saved = yaml.safe_load((sweep_dir / str(i) / ".hydra" / "overrides.yaml").read_text())
        assert set(overrides) <= set(saved), (overrides, saved)
    assert not run_dir.exists()


def test_jobs_are_split_as_hydra_splits_a_sweep():
    cfg = {"hydra": {"sweeper": {"_target_": "x.BasicSweeper", "params": {"seed": "0,1"}}}}
    jobs = sweep_jobs(["-m", "hydra/launcher=parallel", "model=a,b", "scale=m"], cfg)
    assert jobs == [
        [f"seed={s}", f"model={m}", "scale=m"] for s, m in itertools.product("01", "ab")
    ]
