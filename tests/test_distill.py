import numpy as np
import onnxruntime
import pytest
import torch
from conftest import make_cfg
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer

from cocktail.checkpoint import load_buffer, save_buffer
from cocktail.context import Context
from cocktail.distill import fgsm_step, pgd_step, train_student
from cocktail.experts import LinearController, PolynomialController
from cocktail.export import export_controller, load_exported_state
from cocktail.io import ArtefactError
from cocktail.mixing import MixedController
from cocktail.nets import MLPController, MLPSpec
from cocktail.ppo import make_weights_net
from cocktail.stages import stage_distill
from cocktail.systems import ControlSystem, make_plant
from cocktail.verify.lipschitz import controller_spectral_product

TEACHER = LinearController(torch.tensor([[2.0, 3.0]]))


def teacher_buffer(n=4000, batch=128):
    g = torch.Generator().manual_seed(0)
    s = torch.rand(n, 2, generator=g) * 4 - 2
    buffer = ReplayBuffer(storage=LazyTensorStorage(n), batch_size=batch)
    buffer.extend(TensorDict({"state": s, "u": TEACHER(s)}, batch_size=[n]))
    return buffer


def test_fgsm_and_pgd_steps_increase_the_loss():
    torch.manual_seed(0)
    student = MLPController(MLPSpec(2, 1, [16]))
    s = torch.rand(512, 2) * 4 - 2
    u = TEACHER(s)
    delta = torch.tensor([0.2, 0.2])
    mse = lambda x: nn.functional.mse_loss(student(x), u).item()  # noqa: E731
    adv = fgsm_step(student, s, u, delta)
    assert mse(adv) > mse(s)
    assert torch.allclose((adv - s).abs(), delta.expand_as(s))
    adv_pgd = pgd_step(student, s, u, delta, 5, torch.Generator().manual_seed(0))
    assert mse(adv_pgd) > mse(s)
    assert ((adv_pgd - s).abs() <= delta + 1e-6).all()


def test_p0_lambda0_is_direct_distillation():
    cfg = make_cfg("distill.steps=200", "distill.p=0", "distill.l2=0", "distill.delta=[0.2,0.2]")
    plant = make_plant(cfg.system)
    direct, _ = train_student(teacher_buffer(), cfg.distill, plant, "mse", "d", progress=False)
    fgsm, _ = train_student(teacher_buffer(), cfg.distill, plant, "fgsm_prob", "f", progress=False)
    for (k, a), b in zip(direct.state_dict().items(), fgsm.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    cfg_robust = make_cfg("distill.steps=200", "distill.p=1", "distill.l2=0", "distill.delta=[0.2,0.2]")
    robust, _ = train_student(teacher_buffer(), cfg_robust.distill, plant, "fgsm_prob", "r", progress=False)
    assert not torch.equal(robust.net[0].weight, direct.net[0].weight)


def test_tiny_run_fits_a_known_teacher():
    cfg = make_cfg("distill.steps=3000", "distill.hidden=[32]")
    student, stats = train_student(teacher_buffer(), cfg.distill, make_plant(cfg.system), "mse", "d", progress=False)
    s = torch.rand(1000, 2) * 4 - 2
    err = (student(s) - TEACHER(s)).abs().mean().item()
    scale = TEACHER(s).abs().mean().item()
    assert err < 0.05 * scale, (err, scale)


def test_dagger_hands_back_the_round_the_validation_selects():
    """Every DAgger round's student is a candidate: here validation finds each round less safe than the one before
    (a paired test would call these 10 states chance, so the scores carry no flags), and the first fit comes back,
    its weights unchanged by the refits; without a scorer the last round's student is returned."""
    from cocktail.distill import dagger

    cfg = make_cfg("distill.steps=100", "distill.dagger_rounds=2", "distill.dagger_steps=50", "distill.num_rollouts=8",
                   "distill.hidden=[8]")
    plant = make_plant(cfg.system, batch_size=cfg.distill.num_rollouts)
    first, _ = train_student(teacher_buffer(), cfg.distill, plant, "mse", "d", progress=False)
    start = {k: v.clone() for k, v in first.state_dict().items()}
    scores = iter([0.9, 0.8, 0.7])
    picked, _, stats = dagger(first, TEACHER, teacher_buffer(), cfg.distill, "mse", plant, "d", progress=False,
                              select=lambda student: {"safe_rate": next(scores), "energy": 1.0})
    assert stats["selected"] == "round 0" and [r["validation"]["safe_rate"] for r in stats["rounds"]] == [0.8, 0.7]
    assert all(torch.equal(picked.state_dict()[k], v) for k, v in start.items())
    last, _, stats = dagger(first, TEACHER, teacher_buffer(), cfg.distill, "mse", plant, "d", progress=False)
    assert "selected" not in stats and not torch.equal(last.net[0].weight, start["net.0.weight"])


def test_a_students_time_is_split_into_its_fits_validations_and_rollouts():
    """stats["wall_time_s"] is the whole student (every DAgger round), and its split adds up to it."""
    import time

    from cocktail.distill import distil

    cfg = make_cfg("distill.steps=100", "distill.dagger_rounds=2", "distill.dagger_steps=50", "distill.num_rollouts=8",
                   "distill.hidden=[8]")
    plant = make_plant(cfg.system, batch_size=cfg.distill.num_rollouts)

    def slow(student):  # a validation that takes 50 ms, three times (the first fit and two rounds)
        time.sleep(0.05)
        return {"safe_rate": 1.0, "energy": 1.0}

    _, stats, _ = distil(teacher_buffer(), TEACHER, cfg.distill, "mse", "d", plant, plant, slow)
    split = stats["seconds"]
    assert 0.15 <= split["validation"] < 0.5 and split["rollouts"] > 0
    assert split["steps"] > sum(r["wall_time_s"] for r in stats["dagger"]["rounds"])  # and the first fit's
    assert sum(split.values()) == pytest.approx(stats["wall_time_s"])


def test_robust_distillation_lowers_the_lipschitz_constant():
    base = ["distill.steps=3000", "distill.hidden=[32]", "distill.delta=[0.3,0.3]"]
    plant = make_plant(make_cfg().system)
    direct, _ = train_student(teacher_buffer(), make_cfg(*base).distill, plant, "mse", "d", progress=False)
    robust, _ = train_student(teacher_buffer(), make_cfg(*base, "distill.l2=0.01", "distill.p=0.5").distill, plant,
                              "fgsm_prob", "r", progress=False)
    assert controller_spectral_product(robust) < controller_spectral_product(direct)


def test_buffer_roundtrip_and_corruption(tmp_path):
    buffer = teacher_buffer(100)
    save_buffer(buffer, tmp_path / "buffer.pt")
    again = load_buffer(tmp_path / "buffer.pt", 16)
    assert torch.equal(again[:]["state"], buffer[:]["state"])
    with pytest.raises(ArtefactError, match="nothere"):
        load_buffer(tmp_path / "nothere.pt", 16)
    (tmp_path / "broken.pt").write_bytes((tmp_path / "buffer.pt").read_bytes()[:100])
    with pytest.raises(ArtefactError, match="broken.pt"):
        load_buffer(tmp_path / "broken.pt", 16)


def controllers_to_export():
    experts = nn.ModuleDict({"lin": TEACHER, "poly": PolynomialController([1.0, -0.5], [[1, 0], [0, 3]], 4.0)})
    cfg = make_cfg()
    torch.manual_seed(0)
    mixed = MixedController(make_weights_net(2, 2, "weights", cfg.mix), experts, "weights", 2.0, [-20.0], [20.0])
    switch = MixedController(make_weights_net(2, 2, "switch", cfg.switch), experts, "switch", 2.0, [-20.0], [20.0])
    student = MLPController(MLPSpec(2, 1, [25]))
    lipschitz = MLPController(MLPSpec(2, 1, [25], spectral_norm=True)).eval()
    return {"A_W": mixed, "A_S": switch, "kappa": student, "kappa_sn": lipschitz, "poly": experts["poly"]}


@pytest.mark.parametrize("method", ["A_W", "A_S", "kappa", "kappa_sn", "poly"])
def test_onnx_export_matches_torch(method, tmp_path):
    cfg = make_cfg("system=oscillator")
    plant = ControlSystem(cfg.system, batch_size=1)
    controller = controllers_to_export()[method]
    export_controller(method, controller, cfg, plant, tmp_path)
    session = onnxruntime.InferenceSession(str(tmp_path / "controllers" / f"{method}.onnx"))
    assert [i.name for i in session.get_inputs()] == ["state"]
    s = (torch.rand(300, 2) * 8 - 4).float()  # beyond X too, where clipping to U matters
    (u_onnx,) = session.run(None, {"state": s.numpy()})
    with torch.no_grad():
        u_torch = controller(s).clamp(-20, 20).numpy()
    assert u_onnx.shape == (300, 1) and u_onnx.dtype == np.float32
    np.testing.assert_allclose(u_onnx, u_torch, atol=1e-5, rtol=1e-5)
    name, saved_cfg, state = load_exported_state(tmp_path / "controllers" / f"{method}.pt")
    assert name == method and saved_cfg.system.name == "oscillator" and state


def test_distill_without_teacher_names_the_missing_checkpoint(tmp_path):
    with pytest.raises(ArtefactError, match=r"mix/best\.pt"):
        stage_distill(Context(make_cfg("system=oscillator"), tmp_path))


def test_no_progress_bar_when_the_output_is_not_a_terminal(capfd, monkeypatch):
    """A run whose output goes to a file writes no carriage returns: bars only on a terminal, TQDM_DISABLE honoured."""
    import sys

    from cocktail.progress import progress_bar

    cfg = make_cfg("distill.steps=50")
    train_student(teacher_buffer(), cfg.distill, make_plant(cfg.system), "mse", "d", progress=True)
    assert "\r" not in capfd.readouterr().err  # pytest's captured stderr is not a terminal
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert not progress_bar(range(3)).disable
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert progress_bar(range(3)).disable


@pytest.mark.parametrize("safe, worst, strength, tried", [
    ((200,), None, 1.0, [1.0]),                  # full strength as safe as the teacher: kept, nothing else trained
    ((150, 200), None, 0.5, [1.0, 0.5]),         # half strength is
    ((150, 150, 200), None, 0.0, [1.0, 0.5, 0.0]),  # neither, and kappa_D is safer than both: its weights
    ((150, 150, 150), None, 1.0, [1.0, 0.5, 0.0]),  # none as safe as the teacher, all as safe as each other: strongest
    ((200, 200), (80, 120), 0.5, [1.0, 0.5]),    # full strength as safe, but less robust than kappa_D (100 states)
    ((200, 200, 200), (80, 90), 0.0, [1.0, 0.5, 0.0]),  # both less robust: kappa_D's weights
    ((200,), (97,), 1.0, [1.0]),                 # 3 states fewer under attack: not shown less robust (p = 1/8)
    ((200, 200), (94, 97), 0.5, [1.0, 0.5]),     # 6 fewer is (p = 1/64)
])
def test_kappa_star_is_never_less_safe_than_it_could_be(safe, worst, strength, tried):
    """The robust distillation's strength goes down distill.strengths until kappa* is as safe as its teacher on
    validation (the one rule: a sign test on the states only one of the two keeps) and, where its worst case under
    attack is measured, not shown less robust than kappa_D by the same test; if none is both, the strongest of the students no less robust
    and as safe as the safest of them, kappa_D (strength 0) among them."""
    from cocktail.distill import robust_without_loss
    from cocktail.metrics import pack_flags

    d = make_cfg("system=oscillator", "distill.steps=50", "distill.dagger_rounds=0", "distill.hidden=[8]").distill
    plant = make_plant(make_cfg("system=oscillator").system)
    kappa_d = MLPController(MLPSpec(2, 1, [8]))
    students = []  # in the order they are scored: one per strength, then kappa_D

    def index(controller) -> int:
        if not any(controller is s for s in students):
            students.append(controller)
        return next(i for i, s in enumerate(students) if s is controller)

    def flagged(kept: int) -> dict:  # the first `kept` of the 200 validation states safe
        flags = torch.arange(200) < kept
        return {"safe_rate": kept / 200, "energy": 1.0, "safe_states": pack_flags(flags), "same_safety_level": 0.05}

    def select(controller):  # the teacher keeps all 200 validation states; the i-th student safe[i] of them
        return flagged(200 if controller is TEACHER else safe[index(controller)])

    def robustness(controller):  # under attack at eps 0.1 kappa_D keeps 100 states; the i-th robust student worst[i]
        return {"0.1": flagged(100 if controller is kappa_d else worst[index(controller)])}

    student, stats, _ = robust_without_loss(teacher_buffer(400), TEACHER, d, "fgsm_prob", kappa_d, plant, plant,
                                            select, robustness=None if worst is None else robustness)
    robustness = stats["robustness"]
    assert robustness["strength"] == strength and robustness["teacher_safe_rate"] == 1.0
    assert [t["strength"] for t in robustness["tried"]] == tried
    assert robustness["kappa_D_worst"] == ({} if worst is None else {"0.1": 0.5})
    assert stats["kappa_D_worst"] == ({} if worst is None else {"0.1": flagged(100)})  # with its states: refine's floor
    robust = [t["worst"] for t in robustness["tried"] if t["strength"]]  # what each robust student's worst case was
    assert robust == ([{}] * len(robust) if worst is None else [{"0.1": w / 200} for w in worst[:len(robust)]])
    same = all(torch.equal(a, b) for a, b in zip(student.state_dict().values(), kappa_d.state_dict().values()))
    assert same == (strength == 0.0) and student is not kappa_d  # kappa_D's weights in a copy, or a robust student
