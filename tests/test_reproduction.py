"""The reproduction path on a small case: tables, figures, references and method ordering,
and the vectorised multi-seed filter against stand-alone filters."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from run_scripts import run_together
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.config_schema import LoggerConfig
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.reproduction import (
    check_settings,
    collect,
    load_results,
    plot_setting,
    run_setting,
    save_result,
    seed_statistics,
    setting_config,
    t_quantile_975,
    write_tables,
)
from oldpf_td.modules.nets import load_into_ensemble
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior

ROOT = Path(__file__).resolve().parents[1]


def _small_config(settings: list[str]):
    with initialize_config_dir(config_dir=str(Path("configs").resolve()), version_base="1.3"):
        cfg = compose("reproduce")
    OmegaConf.set_struct(cfg, False)
    cfg.optimizer = {"name": "adamw", "lr": 0.002, "weight_decay": 0.01}
    cfg.logger = LoggerConfig(kind="none", project="test")  # a typed node takes its dataclass
    cfg.update({"settings": settings, "num_seeds": 2, "steps": 200, "num_particles": 50})
    cfg.pretrain.trajectories = 40
    cfg.pretrain.length = 20
    cfg.reference.particles = 2000
    cfg.reference.noise_inflation = 30.0
    return cfg


@pytest.fixture(scope="module")
def small_runs():
    torch.manual_seed(0)
    cfg = _small_config(["lgssm2", "tracking"])
    return cfg, [run_setting(cfg, setting) for setting in cfg.settings]


def test_tables_have_every_setting_method_and_reference(small_runs, tmp_path) -> None:
    cfg, results = small_runs
    markdown = write_tables(results, tmp_path, cfg.variant)
    for setting in ("lgssm2", "tracking"):
        methods = ("optimal reference", "constant_prior_mean", "constant_stream_mean*")
        for method in (*methods, "pretrained", "ol_dpf", "oracle"):
            assert f"| {setting} | {method} |" in markdown
    rows = (tmp_path / "table_code.csv").read_text().strip().splitlines()
    assert rows[0].startswith("setting,method,pooled_mean,pooled_std,seed_mean,seed_std")
    assert len(rows) == 1 + 2 * 6
    for result in results:  # the constants against their definition, on the setting's own streams
        setting = setting_config(cfg, result["setting"])
        state = experiment_data(setting, list(result["seeds"])).stream["state"]
        at_mean = (state - state.mean(1, keepdim=True)).norm(dim=-1)
        torch.testing.assert_close(result["baselines"]["constant_stream_mean*"], at_mean)
    for result in results:
        for r in result["methods"].values():
            assert r["errors"].shape == (2, 200)
            assert bool(torch.isfinite(r["errors"]).all())


def test_the_kalman_reference_beats_every_learned_filter(small_runs) -> None:
    # The Kalman filter is optimal for the LGSSM: no learned filter can beat it on average,
    # and with 200 steps x 2 seeds the gap (several times) is far outside Monte Carlo error.
    _, results = small_runs
    lgssm = next(r for r in results if r["setting"] == "lgssm2")
    reference = lgssm["reference"].mean().item()
    for method, r in lgssm["methods"].items():
        assert r["errors"].mean().item() > 1.5 * reference, method


def test_figures_are_written(small_runs, tmp_path) -> None:
    _, results = small_runs
    for result in results:
        path = tmp_path / f"{result['setting']}.png"
        plot_setting(result, path, every=25)
        assert path.stat().st_size > 1000


def test_seed_statistics_pool_all_steps() -> None:
    errors = torch.tensor([[1.0, 2.0, 3.0], [5.0, 6.0, 7.0]])
    stats = seed_statistics(errors)
    assert stats["pooled_mean"] == pytest.approx(4.0)
    assert stats["pooled_std"] == pytest.approx(errors.flatten().std().item())
    assert stats["seed_std"] == pytest.approx(math.sqrt(8.0))


@pytest.mark.parametrize(("df", "exact"), [(10, 2.228139), (20, 2.085963), (49, 2.009575)])
def test_t_quantile(df: int, exact: float) -> None:
    assert t_quantile_975(df) == pytest.approx(exact, abs=3e-3)


def test_vectorised_members_agree_with_stand_alone_filters() -> None:
    """E members with the same parameters and data as one stand-alone filter give the same
    distribution of log-likelihood estimates (their random draws differ, so compare statistically)."""
    torch.manual_seed(0)
    d, members, repeats = 2, 16, 16
    params = lgssm_params(d, "online", "code")
    stream = simulate_lgssm(params, 1, 30, generator=torch.Generator().manual_seed(1))
    prior = GaussianPrior(torch.zeros(d), torch.eye(d))
    single = nf_dpf(d, d, prior, num_particles=50)
    with torch.no_grad():
        for p in single.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ensemble = nf_dpf(d, d, prior, num_particles=50, ensemble_size=members)
    load_into_ensemble(ensemble, single)
    window = TensorDict({"observation": stream["observation"].expand(members, -1, -1)}, [members, 30])
    with torch.no_grad():
        vectorised = ensemble.filter(window)[0]["log_evidence"].sum(-1)
        alone = torch.cat([single.filter(stream)[0]["log_evidence"].sum(-1) for _ in range(repeats)])
    difference = vectorised.mean() - alone.mean()
    standard_error = math.sqrt(vectorised.var() / members + alone.var() / repeats)
    assert abs(difference.item()) < 4 * standard_error


def test_seed_table_lists_every_seed(small_runs, tmp_path) -> None:
    cfg, results = small_runs
    write_tables(results, tmp_path, cfg.variant)
    rows = (tmp_path / "seeds_code.csv").read_text().strip().splitlines()
    assert rows[0] == "setting,method,seed,pooled_rmse,final_rmse,pretrain_last_over_lowest,window_elbo"
    assert len(rows) == 1 + 2 * 4 * 2  # settings x (reference + 3 methods) x seeds
    first = next(r for r in results if r["setting"] == "lgssm2")
    pooled = float(rows[1].split(",")[3])
    assert pooled == pytest.approx(first["reference"][0].mean().item())
    assert rows[1].split(",")[5] == "", "the reference is not trained"
    oracle_rows = [row.split(",") for row in rows if row.startswith("lgssm2,oracle,")]
    second = [step[1] for step in first["pretrain_member_losses"]]  # the second seed's losses
    assert oracle_rows[1][2] == str(first["seeds"][1])
    assert float(oracle_rows[1][5]) == pytest.approx(second[-1] / min(second))
    assert rows[1].split(",")[6] == "", "the reference has no ELBO"
    # Each seed's ELBO column, averaged over the seeds, is the learner's own per-window
    # log-evidence (averaged over the streams as it logs it) averaged over the windows.
    oracle = first["methods"]["oracle"]
    column = torch.tensor([float(row[6]) for row in oracle_rows])
    assert column.shape == (2,) and bool(torch.isfinite(column).all())
    assert column.mean().item() == pytest.approx(oracle["log_evidence"], rel=1e-5)
    assert column[0].item() != pytest.approx(column[1].item()), "one value per seed"


def test_a_stopped_method_gets_a_row_and_the_others_stay(small_runs, tmp_path) -> None:
    cfg, results = small_runs
    stopped = dict(results[0], methods={**results[0]["methods"], "ol_dpf": {"stopped": "non-finite loss"}})
    markdown = write_tables([stopped], tmp_path, cfg.variant)
    assert f"| {stopped['setting']} | ol_dpf | stopped: non-finite loss |" in markdown
    assert f"| {stopped['setting']} | oracle | " in markdown
    plot_setting(stopped, tmp_path / "fig.png")


def test_tracking_known_setting_injects_the_measurement_form() -> None:
    from oldpf_td.experiments.reproduction import setting_config

    cfg = _small_config(["tracking_known"])
    assert setting_config(cfg, "tracking_known").filter.measurement == "known"
    assert setting_config(cfg, "tracking").filter.measurement == "flow"


def test_tracking_kinematic_setting_adds_the_starts_method_and_its_rate() -> None:
    from oldpf_td.experiments.reproduction import setting_config

    cfg = _small_config(["tracking_kinematic"])
    kinematic = setting_config(cfg, "tracking_kinematic")
    assert (kinematic.filter.dynamics, kinematic.filter.measurement) == ("known", "known")
    assert list(kinematic.methods) == [*cfg.methods, "ol_dpf_starts", "oracle_starts"]
    assert kinematic.online.lr == 0.05
    plain = setting_config(cfg, "tracking")
    assert "ol_dpf_starts" not in plain.methods and plain.filter.dynamics == "flow"
    assert plain.online.lr == cfg.online.lr


def test_the_reference_depends_only_on_its_own_inputs(small_runs) -> None:
    # run_setting seeds the reference's draws, so recomputing it alone (as a re-tabulation
    # from saved errors does) gives the run's figures exactly.
    from oldpf_td.experiments.registry import experiment_data
    from oldpf_td.experiments.reproduction import (
        optimal_reference_errors,
        reference_inflation,
        setting_config,
    )

    base, results = small_runs
    cfg = setting_config(base, "tracking")
    data = experiment_data(cfg, cfg.seeds)
    torch.manual_seed(base.first_seed)
    inflation = reference_inflation(base.reference, cfg.variant)
    alone = optimal_reference_errors(data, cfg.variant, base.reference.particles, inflation)
    tracking = next(r for r in results if r["setting"] == "tracking")
    assert torch.equal(alone, tracking["reference"])


def test_settings_the_run_could_not_finish_are_refused_up_front() -> None:
    with pytest.raises(ValueError, match=r"unknown settings \['lgssm3'\]"):
        check_settings(OmegaConf.create({"settings": ["lgssm2", "lgssm3"], "study": {"obs_norm": False}}))
    with pytest.raises(ValueError, match=r"setting 'tracking_known'.*drop it"):
        check_settings(OmegaConf.create({"settings": ["tracking_known"], "study": {"obs_norm": True}}))
    check_settings(OmegaConf.create({"settings": ["lgssm2", "lgssm10"], "study": {"obs_norm": True}}))


def test_known_lgssm_form_learns_the_paper_shift_online() -> None:
    # The paper variant's emission moves from 0.5 I to 10 I: the filter that keeps the
    # pre-training model is about 18 from the truth (a Kalman filter with those parameters:
    # 18.0 at d = 2), and 50 windows of ELBO steps at online.lr = 0.05 move C a long way
    # towards 10 I. The gap is several times the pre-trained filter's error, on each seed.
    from oldpf_td.experiments.reproduction import setting_config

    cfg = _small_config(["lgssm2_known"])
    cfg.update({"variant": "paper", "steps": 500})
    known = setting_config(cfg, "lgssm2_known")
    assert (known.filter.dynamics, known.filter.measurement, known.online.lr) == ("known", "known", 0.05)
    torch.manual_seed(0)
    result = run_setting(cfg, "lgssm2_known")
    per_seed = {method: r["errors"].mean(1) for method, r in result["methods"].items()}
    assert bool((per_seed["pretrained"] > 8.0).all())
    assert bool((per_seed["ol_dpf"] < 0.7 * per_seed["pretrained"]).all()), per_seed
    assert bool((result["reference"].mean(1) < 0.1).all())


def _without_wall_times(markdown: str) -> list[str]:
    """The table's rows less their last cell, the wall time (the only figure a rerun changes)."""
    return [row.rsplit("|", 2)[0] for row in markdown.splitlines() if row.startswith("| ")]


def test_collect_gathers_the_jobs_results_in_the_order_of_the_settings(small_runs, tmp_path) -> None:
    cfg, results = small_runs
    sweep = tmp_path / "sweep"
    for number, result in enumerate(reversed(results)):  # the jobs ran longest first: tracking first
        job = sweep / f"{number}_{result['setting']}"
        job.mkdir(parents=True)
        save_result({**result, "seconds": 1.0}, job)
    markdown = collect(sweep, cfg)
    alone = tmp_path / "alone"
    alone.mkdir()
    assert markdown == write_tables(results, alone, cfg.variant)
    for name in ("table_code.md", "table_code.csv", "seeds_code.csv"):
        assert (sweep / name).read_text() == (alone / name).read_text(), name
    errors = torch.load(sweep / "errors_code.pt", weights_only=True)
    assert list(errors) == ["lgssm2", "tracking"]
    assert torch.equal(errors["tracking"]["oracle"], results[1]["methods"]["oracle"]["errors"])
    for setting in ("lgssm2", "tracking"):
        assert (sweep / f"fig_{setting}_code.png").stat().st_size > 1000
    with pytest.raises(FileNotFoundError, match=r"no result for settings \['lgssm5'\]"):
        load_results(sweep, ["lgssm2", "lgssm5"])
    with pytest.raises(ValueError, match=r"settings \['tracking'\], which are not in"):
        load_results(sweep, ["lgssm2"])
    again = sweep / "2_lgssm2"
    again.mkdir()
    save_result({**results[0], "seconds": 1.0}, again)
    with pytest.raises(ValueError, match="several results for one setting"):
        load_results(sweep, ["lgssm2", "tracking"])


#: The tiny protocol of `_small_config`, as command-line overrides of benchmarks/reproduce.py.
TINY = [
    "settings=[lgssm2,tracking]",
    "num_seeds=2",
    "steps=200",
    "num_particles=50",
    "pretrain.trajectories=40",
    "pretrain.length=20",
    "reference.particles=2000",
    "reference.noise_inflation=30.0",
]


def test_the_multirun_through_joblib_gathers_the_table_of_the_sequential_run(tmp_path) -> None:
    """``-m`` runs one job per setting through hydra's joblib launcher (two at once, tracking
    first) and the callback gathers the same table as the single run that runs both settings in
    one process, number for number."""
    script = str(ROOT / "benchmarks" / "reproduce.py")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    commands = {
        "single": [*TINY, f"hydra.run.dir={tmp_path / 'single'}"],
        "multirun": ["-m", *TINY, f"hydra.sweep.dir={tmp_path / 'sweep'}"],
    }
    done = run_together({name: [script, *args] for name, args in commands.items()}, tmp_path, env, 900)
    for name, completed in done.items():
        assert completed.returncode == 0, (name, completed.stderr[-3000:])
    single, sweep = tmp_path / "single", tmp_path / "sweep"
    jobs = sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert jobs == ["0_tracking", "1_lgssm2"], "one job per setting, the long one first"
    assert (sweep / "0_tracking" / "result_tracking.pt").exists()
    gathered, sequential = (folder / "table_code.md" for folder in (sweep, single))
    assert _without_wall_times(gathered.read_text()) == _without_wall_times(sequential.read_text())
    assert (sweep / "seeds_code.csv").read_text() == (single / "seeds_code.csv").read_text()
    assert (sweep / "fig_tracking_code.png").exists() and (sweep / "errors_code.pt").exists()
    assert "gathered 2 settings into" in done["multirun"].stdout
