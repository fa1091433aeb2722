"""``--kernel`` of ``toapos fit --method gibbs`` and ``toapos compare`` [N-51, N-37].

The kernels themselves are tested in test_gibbs.py; here the options' wiring: what reaches
``fit_mixture`` (replaced by a recorder that stops the run, so no sampler is compiled)."""

import pandas as pd
import pytest
from test_selection import bimodal

from toapos.cli import main
from toapos.cli._tables import GIBBS_KERNELS
from toapos.inference import gibbs
from toapos.inference import mixture_fit as mf


class Stop(Exception):
    """Raised by the recorders: the wiring is checked, the fit is not run."""


@pytest.fixture(scope="module")
def errors_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("gibbscli") / "errors.csv"
    pd.DataFrame({"error_m": bimodal(2)}).to_csv(path, index=False)
    return path


def _recorder(seen):
    def record(*args, **kwargs):
        seen.append(kwargs)
        raise Stop

    return record


def test_the_cli_offers_the_library_kernels():
    assert GIBBS_KERNELS == gibbs.KERNELS


@pytest.mark.parametrize("kernel", [None, "alg6"])
def test_fit_passes_the_kernel_to_the_gibbs_fit(kernel, errors_csv, tmp_path, monkeypatch):
    """--kernel K reaches fit_mixture as kernel=K; without it the library default applies."""
    seen = []
    monkeypatch.setattr(mf, "fit_mixture", _recorder(seen))
    argv = ["fit", str(errors_csv), "--columns", "error_m", "--components", "2", "--method",
            "gibbs", "--out", str(tmp_path / "fit.json"), "--quiet"]
    with pytest.raises(Stop):
        main(argv + ([] if kernel is None else ["--kernel", kernel]))
    assert seen[0]["method"] == "gibbs" and seen[0].get("kernel") == kernel


@pytest.mark.parametrize("out", ["fits.json", "fits.parquet"])
def test_grouped_fits_pass_the_kernel_to_each_group(out, errors_csv, tmp_path, monkeypatch):
    """fit --group-by with --kernel (the grouped route, also its Parquet output and the Dask
    engine's options): every group's fit_mixture gets kernel=K."""
    from toapos.analysis import network as net

    frame = pd.read_csv(errors_csv).assign(cell=lambda f: ["a", "b"] * (len(f) // 2))
    path = tmp_path / "cells.csv"
    frame.to_csv(path, index=False)
    seen = []
    monkeypatch.setattr(mf, "fit_mixture", _recorder(seen))
    with pytest.raises(Stop):
        main(["fit", str(path), "--columns", "error_m", "--components", "2", "--method",
              "gibbs", "--kernel", "imh", "--group-by", "cell", "--out", str(tmp_path / out),
              "--quiet"])
    assert seen[0]["kernel"] == "imh"
    assert net._options(2, "gibbs", 0, {"kernel": "alg6"})["kernel"] == "alg6"  # dask's too


def test_compare_passes_the_kernel_to_gibbs_only(errors_csv, tmp_path, monkeypatch):
    """compare --kernel imh: Gibbs gets the kernel and the shared sizes, NUTS the sizes alone,
    down to compare_fits' call of fit_mixture."""
    from toapos.analysis import compare

    seen = []
    monkeypatch.setattr(compare, "fit_mixture", _recorder(seen))
    with pytest.raises(Stop):
        main(["compare", str(errors_csv), "--columns", "error_m", "--components", "2",
              "--samples", "50", "--kernel", "imh", "--out", str(tmp_path / "cmp"), "--quiet"])
    assert seen[0]["method"] == "em" and "kernel" not in seen[0]
    kw = {"gibbs": {"num_samples": 50, "kernel": "imh"}, "nuts": {"num_samples": 50}}
    for method, want in (("gibbs", kw["gibbs"]), ("nuts", kw["nuts"])):
        seen.clear()
        with pytest.raises(Stop):
            compare.compare_fits(bimodal(2), 2, methods=(method,), bayes_kwargs=kw)
        assert seen[0]["method"] == method
        assert {k: seen[0][k] for k in want} == want and ("kernel" in seen[0]) == (
            method == "gibbs")


@pytest.mark.parametrize("argv, needle", [
    (["fit", "--method", "gibbs", "--components", "2", "--kernel", "nope"], "--kernel"),
    (["compare", "--components", "2", "--kernel", "nope"], "--kernel"),
    (["fit", "--method", "em", "--components", "2", "--kernel", "imh"], "--method gibbs"),
])
def test_bad_kernel_is_one_line_and_exit_2(argv, needle, errors_csv, tmp_path, capsys):
    out = tmp_path / "never.json"
    try:
        code = main([argv[0], str(errors_csv), "--columns", "error_m", *argv[1:], "--out",
                     str(out), "--quiet"])
    except SystemExit as exc:  # argparse's choices
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and "\n" not in err and "Traceback" not in err, err
    assert not out.exists()


def test_the_memory_check_sizes_each_sampler_by_its_own_defaults(tmp_path, monkeypatch, capsys):
    """[N-38] on 50,000 rows: Gibbs's default 16 x 500 kept draws of the replicated data need
    ~6.4 GB (refused, exit 2); NUTS's own 2 x 500 need ~0.8 GB (the fit starts)."""
    import numpy as np

    path = tmp_path / "big.csv"
    rng = np.random.default_rng(0)
    pd.DataFrame({"error_m": np.concatenate([rng.normal(0, 1, 30_000),
                                             rng.normal(8, 2, 20_000)])}).to_csv(path,
                                                                                 index=False)
    argv = ["fit", str(path), "--columns", "error_m", "--components", "2", "--out",
            str(tmp_path / "fit.json"), "--quiet", "--outliers", "none"]
    seen = []
    monkeypatch.setattr(mf, "fit_mixture", _recorder(seen))
    assert main([*argv, "--method", "gibbs"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--chains 16 x --samples 500 on 50,000 rows" in err and "\n" not in err, err
    with pytest.raises(Stop):
        main([*argv, "--method", "nuts"])
    assert seen[0]["method"] == "nuts"
