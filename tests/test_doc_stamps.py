"""Docs that cannot go stale silently: each generated document against the code that made its numbers.

Every document under ``docs/`` that carries measured figures names the revision it was written at
(its stamp). A document is *stale* when a module that decides its figures — its script and the
library code the script runs — differs in code at ``HEAD`` from the stamp's revision. "Differs in
code" compares the modules' syntax trees with docstrings removed, so a comment or a docstring
does not make a document stale, and any change of what runs does.

A stale document is allowed only when :data:`KNOWN_STALE` says so, with why it was not re-run;
the test fails on staleness that is not declared, and on a declaration that is no longer true
(once the document is regenerated, its entry must go). The README points at this list.
"""

from __future__ import annotations

import ast
import re
import subprocess
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CORE = ("emgps_casadi/em/optimizer.py", "emgps_casadi/em/steps.py", "emgps_casadi/em/mstep.py",
        "emgps_casadi/em/observations.py", "emgps_casadi/em/settings.py", "emgps_casadi/em/loop.py",
        "emgps_casadi/dynamics", "emgps_casadi/inference", "emgps_casadi/learning_loop/skeleton.py",
        "emgps_casadi/evaluation/fresh_rollouts.py", "emgps_casadi/rollouts.py", "emgps_casadi/controllers.py",
        "emgps_casadi/costs.py", "emgps_casadi/casadi_cost.py", "emgps_casadi/evaluation/success_probability.py",
        "emgps_casadi/tasks/protocol.py", "emgps_casadi/compiled_kernels.py", "emgps_casadi/em/stagewise.py",
        "emgps_casadi/em/action_box.py")
"""The modules every EM run's figures depend on."""

POINT_MASS = ("emgps_casadi/envs/pointmass.py", "emgps_casadi/tasks/pointmass.py", "emgps_casadi/evaluation/yardsticks.py",
              "emgps_casadi/evaluation/success_test.py")
REACHER = ("emgps_casadi/envs/reacher", "emgps_casadi/tasks/reacher.py", "emgps_casadi/trajopt/ilqg.py",
           "emgps_casadi/trajopt/noise_aware_lq.py", "emgps_casadi/evaluation/reacher_yardsticks.py")
GPS = ("emgps_casadi/gps", "emgps_casadi/policy", "emgps_casadi/trajopt/kl_lqr.py", "emgps_casadi/trajopt/pi2.py",
       "emgps_casadi/trajopt/pilqr.py")
STUDY = ("emgps_casadi/study", "emgps_casadi/evaluation/protocol.py")

DOCS = {
    "docs/em_optimum.md": ("examples/em_optimum.py",) + CORE + POINT_MASS,
    # examples/em_optimum.py --coordinates both --skip-exact --seeds 10 --fit-actions planned --newton-steps 5
    # --newton-gradient-tol 0 --buffer-length 5 (its em_optimum.md)
    "docs/em_process_noise_prior.md": ("examples/em_optimum.py",) + CORE + POINT_MASS,
    # examples/em_optimum.py --coordinates both --newton-solver stagewise (its em_optimum.md and .png)
    "docs/em_stagewise/em_optimum.md": ("examples/em_optimum.py",) + CORE + POINT_MASS,
    # examples/em_optimum.py --coordinates both --skip-exact --seeds 10 --process-noise-prior 0 --fit-actions planned
    # --newton-steps 5 --newton-gradient-tol 0 --buffer-length 5 (the point mass's earlier defaults; its
    # em_optimum.md and .png)
    "docs/em_optimum_mle/em_optimum.md": ("examples/em_optimum.py",) + CORE + POINT_MASS,
    # examples/em_optimum.py --seeds 10 --buffer-length 5 (the point mass's defaults but GPS's buffer; its
    # em_optimum.md and .png)
    "docs/em_optimum_buffer5/em_optimum.md": ("examples/em_optimum.py",) + CORE + POINT_MASS,
    "docs/em_observation_modes.md": ("examples/em_observation_modes.py",) + CORE + POINT_MASS,
    "docs/tested_action.md": ("examples/tested_action.py",) + CORE + POINT_MASS,
    "docs/success_ridge.md": ("examples/success_ridge.py",) + POINT_MASS + ("emgps_casadi/evaluation/success_probability.py",),
    "docs/gps_fidelity.md": ("examples/gps_fidelity.py", "tests/gps_reference.py", "emgps_casadi/trajopt/kl_lqr.py"),
    "docs/gps_baselines.md": ("examples/gps_baselines.py",) + CORE + POINT_MASS + GPS,
    "docs/reacher_yardsticks.md": ("examples/reacher_yardsticks.py",) + REACHER,
    "docs/reacher_em.md": ("examples/reacher_em.py",) + CORE + REACHER,
    "docs/reacher_ring.md": ("examples/reacher_ring.py",) + CORE + REACHER + GPS,
    "docs/reacher_action_bounds.md": ("examples/reacher_action_bounds.py",) + CORE + REACHER,
    "docs/point_mass_step_guard.md": ("examples/point_mass_step_guard.py",) + CORE + POINT_MASS + GPS + STUDY,
    "docs/study/report.md": CORE + POINT_MASS + GPS + STUDY,
    "docs/reacher_study/report.md": CORE + REACHER + GPS + STUDY,
    "docs/performance/bench.md": ("emgps_casadi/bench",) + CORE + POINT_MASS + GPS,
}
"""Each document with figures, and the code that decides them (files or folders of ``.py`` files)."""

_DOC_FOLDER_ONLY = (
    "f1773ce changed examples/reacher_yardsticks.py only to create the --doc file's folder before writing it "
    "(a missing folder was a traceback after the run); nothing it measures or writes changed, as the same change "
    "to examples/gps_fidelity.py showed (its document, re-run at f1773ce, came out the same to every digit)")
_REACHER_FIT_UNCHANGED = (
    "835e235 gave the dynamics fit two settings (DynamicsSettings.fit_actions, and process-noise prior defaults per "
    "system) and 982c9e6 a per-system buffer_length; the Reacher sets none of them, and at the package defaults "
    "(the planned actions, no prior, five iterations) its fit is the one before, GPS's regression included: "
    "docs/reacher_em.md, re-run at 982c9e6, came out the same to every digit")
KNOWN_STALE: dict[str, str] = {
    "docs/reacher_yardsticks.md": _DOC_FOLDER_ONLY,
    "docs/reacher_ring.md": _REACHER_FIT_UNCHANGED,
    "docs/reacher_study/report.md": _REACHER_FIT_UNCHANGED,
}
"""Documents allowed to be stale, each with why it was not re-run (a test checks every entry is still stale)."""

OPT_IN_CHANGES: dict[str, str] = {
    "561beea": "adds EMSettings.clamp_to_action_bounds, off by default: besides two imports, EMStep's new lines run "
               "only with it on (one `if` in EMStep.__init__, one in EMStep.iterate) and em/action_box.py is new; "
               "docs/reacher_em.md, re-run at 561beea, came out the same to every digit",
}
"""Commits that only add what runs behind a setting that is off by default. A document whose code changed
since its stamp by one of them alone (its code at the stamp the same as before the commit, and the same
since the commit) is fresh; with anything else changed it is stale as before."""


def git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def has_history() -> bool:
    try:
        return git("rev-parse", "--is-shallow-repository").strip() == "false"
    except (OSError, subprocess.CalledProcessError):
        return False


pytestmark = pytest.mark.skipif(not has_history(), reason="needs the repository's full git history")


def stamp(doc: str) -> str | None:
    """The revision a document says it was written at (``revision `abc…``` or ``git revision abc…``)."""
    m = re.search(r"revision `?([0-9a-f]{7,40})", (ROOT / doc).read_text())
    return m.group(1) if m else None


def code_of(source: str) -> str:
    """The module's syntax tree without docstrings (also an attribute's, the string after a field):
    what runs, not what is said."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body:
            kept = [s for s in body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant)
                                             and isinstance(s.value.value, str))]
            node.body = kept or [ast.Pass()]
    return ast.dump(tree, annotate_fields=False)


def source_at(revision: str | None, name: str) -> str | None:
    """A file's text at ``revision`` (``None``: the working tree); ``None`` where it does not exist."""
    if revision is None:
        path = ROOT / name
        return path.read_text() if path.exists() else None
    try:
        return git("show", f"{revision}:{name}")
    except subprocess.CalledProcessError:
        return None


@lru_cache(maxsize=None)
def changed_code(revision: str, paths: tuple, until: str | None = None) -> tuple[str, ...]:
    """The ``.py`` files under ``paths`` whose code differs between ``revision`` and ``until`` (default:
    the working tree)."""
    names = git("diff", "--name-only", revision, *([until] if until else []), "--", *paths).split()
    out = []
    for name in names:
        if not name.endswith(".py"):
            continue
        then, now = source_at(revision, name), source_at(until, name)
        if then is None or now is None or code_of(then) != code_of(now):
            out.append(name)
    return tuple(out)


def is_ancestor(old: str, new: str) -> bool:
    return subprocess.run(["git", "merge-base", "--is-ancestor", old, new], cwd=ROOT).returncode == 0


def only_opt_in_changes(revision: str, paths: tuple) -> str | None:
    """The declared opt-in commit that is the only change of ``paths``' code since ``revision``, if one is."""
    for commit in OPT_IN_CHANGES:
        if (is_ancestor(revision, f"{commit}^") and not changed_code(revision, paths, f"{commit}^")
                and not changed_code(commit, paths)):
            return commit
    return None


def staleness(doc: str) -> str | None:
    """Why ``doc`` is stale, or ``None`` when its stamp is at least as new as the code that decides it."""
    rev = stamp(doc)
    if rev is None:
        return "it names no revision"
    try:
        git("cat-file", "-e", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError:
        return f"its revision {rev} is not in the history"
    changed = changed_code(rev, DOCS[doc])
    if not changed or only_opt_in_changes(rev, DOCS[doc]):
        return None
    return f"code changed since {rev[:7]}: {', '.join(changed)}"


@pytest.mark.parametrize("doc", sorted(DOCS))
def test_a_document_is_fresh_or_declared_stale(doc):
    assert (ROOT / doc).exists(), doc
    why = staleness(doc)
    if doc in KNOWN_STALE:
        assert why is not None, f"{doc} is fresh now: remove it from KNOWN_STALE"
    else:
        assert why is None, f"{doc} is stale ({why}): re-run its script, or declare it in KNOWN_STALE with why not"


@pytest.mark.parametrize("commit", sorted(OPT_IN_CHANGES))
def test_a_declared_opt_in_commit_changed_code_that_documents_depend_on(commit):
    """A declaration that changes nothing would hide nothing; one that does must be a commit of this history."""
    assert is_ancestor(commit, "HEAD"), commit
    assert changed_code(f"{commit}^", CORE, commit), commit


def test_an_opt_in_commit_does_not_excuse_other_changes():
    """The exemption covers the declared commit's change only: a document stamped before the change's parent
    with other code changed in between stays stale."""
    commit = next(iter(OPT_IN_CHANGES))
    older = git("rev-list", "-n", "1", f"{commit}^", "--", "emgps_casadi/em/loop.py").strip()  # the previous loop change
    before = git("rev-list", "-n", "1", f"{older}^").strip()
    assert changed_code(before, CORE, f"{commit}^")  # something else changed between before and the commit
    assert only_opt_in_changes(before, CORE) is None


def test_every_document_with_figures_is_checked():
    """A document under docs/ that names a revision is a generated one: it must be in DOCS."""
    stamped = {str(p.relative_to(ROOT)) for p in (ROOT / "docs").rglob("*.md") if stamp(str(p.relative_to(ROOT)))}
    assert stamped <= set(DOCS), sorted(stamped - set(DOCS))
    assert set(KNOWN_STALE) <= set(DOCS)


def test_code_of_ignores_what_is_said_and_sees_what_runs():
    base = 'def f(x):\n    """Twice x."""\n    return 2 * x  # double\n'
    assert code_of(base) == code_of('def f(x):\n    """Two times x, said differently."""\n    return 2 * x\n')
    assert code_of(base) != code_of('def f(x):\n    """Twice x."""\n    return 3 * x\n')
    # an attribute's docstring, the string after a field, is said too; the field's value runs
    field = 'class S:\n    a: int = 1\n    """The a."""\n    b: int = 2\n'
    assert code_of(field) == code_of('class S:\n    a: int = 1\n    """The a, said again."""\n    b: int = 2\n')
    assert code_of(field) == code_of('class S:\n    a: int = 1\n    b: int = 2\n')
    assert code_of(field) != code_of('class S:\n    a: int = 1\n    """The a."""\n    b: int = 3\n')
