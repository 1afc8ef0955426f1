"""dwm_td3bc.py: the Diff-MVE target, the CLI in both world-model modes, its errors."""

import json
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ROOT, run_rl_script, run_script, write_d4rl_file
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import dwm_td3bc


def test_diffusion_mve_target_on_hand_computed_numbers():
    rewards = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    continues = torch.tensor(
        [[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]]
    )  # the second future terminates at step t+1
    bootstrap = torch.tensor([10.0, 10.0])
    target = dwm_td3bc.diffusion_mve_target(rewards, continues, bootstrap, gamma=0.5)
    # 1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10 = 4.0; after the terminal at t+1 nothing more: 1 + 0.5 * 2 = 2.0
    assert torch.allclose(target, torch.tensor([4.0, 2.0]))
    # H = 1 on data is the one-step TD target r + gamma (1 - d) Q(s')
    one_step = dwm_td3bc.diffusion_mve_target(
        torch.tensor([[1.0]]), torch.tensor([[0.0]]), torch.tensor([5.0]), 0.9
    )
    assert one_step.item() == 1.0


def test_dwm_td3bc_end_to_end(dwm_checkpoint, hopper_file, tmp_path):
    results = run_rl_script(
        "dwm_td3bc.py", hopper_file, tmp_path, "--checkpoint", dwm_checkpoint, "--horizon", "5",
        "--num-iterations", "100", "--eval-every", "50", "--batch-size", "64",
    )  # fmt: skip
    assert results["algorithm"] == "DWM-TD3BC" and results["dwm_checkpoint"] == str(dwm_checkpoint)
    assert [e["iteration"] for e in results["evaluations"]] == [50, 100]
    assert results["config"]["horizon"] == 5 and results["config"]["rtg"] == 0.7


def test_model_free_td3bc_end_to_end(hopper_file, tmp_path):
    results = run_rl_script("dwm_td3bc.py", hopper_file, tmp_path, "--world-model", "none", "--num-iterations", "300",
                            "--eval-every", "300")  # fmt: skip
    assert results["algorithm"] == "TD3+BC" and results["dwm_checkpoint"] is None
    (run_dir,) = tmp_path.glob("*/results.json")
    assert "__td3bc__" in run_dir.parent.name  # named after the model-free algorithm


def test_the_readme_loads_and_scores_a_trained_policy(hopper_file, tmp_path):
    run_rl_script("dwm_td3bc.py", hopper_file, tmp_path, "--world-model", "none", "--num-iterations", "100",
                  "--eval-every", "100")  # fmt: skip
    (policy_path,) = tmp_path.glob("*/policy.pt")
    readme = (ROOT / "README.md").read_text()
    snippet = (
        readme.split("### Loading a trained policy")[1].split("```python\n")[1].split("```")[0]
    )
    assert "runs/quickstart/RUN/policy.pt" in snippet and 'policy["evaluation"]' in snippet
    snippet = snippet.replace("runs/quickstart/RUN/policy.pt", str(policy_path))
    result = subprocess.run(
        [sys.executable, "-c", snippet], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    episode_return, score = map(float, result.stdout.split())
    assert np.isclose(score, dwm_td3bc.normalized_score(dwm_td3bc.TASKS["hopper"], episode_return))


def test_d4rl_s_own_file_names_give_the_task_and_its_settings(hopper_file, tmp_path):
    """D4RL's files are named hopper_medium_expert-v2.hdf5, walker2d_medium-v2.hdf5: the task, the
    name and the per-dataset settings (the paper's g_eval for medium-expert) are those of
    hopper-medium-expert-v2, walker2d-medium-v2."""
    walker = tmp_path / "walker2d_medium-v2.hdf5"
    write_d4rl_file(walker, "Walker2d-v4", 200, max_episode_steps=60, seed=0)
    dataset = dwm_td3bc.load_dataset(None, str(walker), "unused", None)
    assert (dataset.name, dataset.task, dataset.eval_env) == (
        "walker2d-medium-v2", "walker2d", "Walker2d-v4"
    )  # fmt: skip
    expert = tmp_path / "hopper_medium_expert-v2.hdf5"
    expert.write_bytes(hopper_file.read_bytes())
    results = run_rl_script("dwm_td3bc.py", expert, tmp_path / "runs", "--world-model", "none",
                            "--num-iterations", "50", "--eval-every", "50")  # fmt: skip
    assert results["dataset"] == "hopper-medium-expert-v2" and results["config"]["rtg"] == 0.8


def test_an_interrupted_run_keeps_its_policy_and_results(hopper_file, tmp_path):
    """results.json and policy.pt are written at every evaluation: kill a long run after its first one."""
    command = [sys.executable, str(ROOT / "dwm_td3bc.py"), "--dataset-path", str(hopper_file), "--world-model", "none",
               "--output-dir", str(tmp_path), "--num-iterations", "1000000", "--eval-every", "50", "--eval-episodes", "1"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not list(tmp_path.glob("*/results.json")) and time.time() < deadline:
            time.sleep(0.5)
    finally:
        process.kill()
        process.wait()
    (results_path,) = tmp_path.glob("*/results.json")
    results = json.loads(results_path.read_text())
    assert (
        results["iterations_done"] < 1_000_000
        and results["evaluations"][-1]["iteration"] == results["iterations_done"]
    )
    policy = torch.load(results_path.parent / "policy.pt", weights_only=False)
    assert set(policy) == {"actor", "act_dim", "obs_mean", "obs_std", "evaluation", "critic"}
    critic = dwm_td3bc.Critic(11, 3)
    critic.load_state_dict(policy["critic"])  # the twin Q networks, whole


def test_missing_checkpoint_names_the_command_that_makes_it(hopper_file, tmp_path):
    rl = ("dwm_td3bc.py", "--dataset-path", hopper_file, "--output-dir", tmp_path)
    result = run_script(*rl)
    last_line = result.stderr.strip().splitlines()[-1]
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert (
        last_line.startswith("error: no DWM checkpoint at") and "(same --output-dir)" in last_line
    )
    # the hint is a command that works: run it (at a tiny budget), and the RL run finds its DWM
    script, *flags = last_line.split("`")[1].split()[1:]
    assert script == "train_dwm.py" and "--dataset-path" in flags  # a file, not a D4RL name
    tiny = ("--preset", "small", "--num-iterations", "5", "--log-every", "5")
    assert run_script(script, *flags, *tiny, "--output-dir", tmp_path).returncode == 0
    result = run_script(*rl, "--num-iterations", "2", "--eval-every", "2", "--eval-episodes", "1")
    assert result.returncode == 0, result.stderr


def test_checkpoint_of_another_dataset_is_refused(dwm_checkpoint, hopper_file, tmp_path):
    other = tmp_path / "walker-tiny-v2.hdf5"
    other.write_bytes(hopper_file.read_bytes())
    result = run_script("dwm_td3bc.py", "--dataset-path", other, "--checkpoint", dwm_checkpoint)
    assert (
        "was trained on 'hopper-tiny-v2', not 'walker-tiny-v2'"
        in result.stderr.strip().splitlines()[-1]
    )


def test_nan_loss_stops_the_run(hopper_file, tmp_path):
    result = run_script(
        "dwm_td3bc.py", "--dataset-path", hopper_file, "--output-dir", tmp_path, "--world-model", "none",
        "--num-iterations", "200", "--log-every", "20", "--learning-rate", "1e30",
    )  # fmt: skip
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "at iteration" in result.stderr.strip().splitlines()[-1] and " is nan" in result.stderr


def test_vectorized_evaluation_equals_episodes_one_by_one():
    torch.manual_seed(0)
    actor = dwm_td3bc.Actor(11, 3)
    obs_mean, obs_std = torch.zeros(11), torch.ones(11)
    returns = dwm_td3bc.evaluate(actor, dwm_td3bc.TASKS["hopper"], 3, 7, obs_mean, obs_std)
    env = gym.make("Hopper-v4")
    for episode in range(3):
        obs, _ = env.reset(seed=7 + episode)
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        assert np.isclose(returns[episode], total, rtol=1e-5), episode


def test_cache_holds_m_futures_of_every_pair_in_order(tmp_path):
    n, m = 10, 3
    data = dwm_td3bc.Transitions(
        torch.arange(n * 2.0).reshape(n, 2),
        torch.zeros(n, 1),
        torch.arange(n * 1.0),
        torch.zeros(n, 2),
        torch.ones(n),
    )
    calls = []

    def rollout(batch):  # stands in for a DWM rollout: a per-pair function of (s_t, a_t) plus noise
        calls.append(len(batch.rewards))
        return batch.rewards[:, None] + torch.rand(len(batch.rewards), 4) * 0.1, batch.observations

    checkpoint = tmp_path / "model.pt"
    checkpoint.write_bytes(b"stands in for a checkpoint: its bytes go into the cache's hash")
    args = dwm_td3bc.Args(futures_per_pair=m, cache_batch_size=12, output_dir=str(tmp_path))
    (rewards, states), _ = dwm_td3bc.rollout_cache(rollout, data, checkpoint, {}, args)
    assert rewards.shape == (n, m, 4) and states.shape == (n, m, 2)
    assert calls == [
        1,
        12,
        12,
        6,
    ]  # one future for the memory estimate, then 4 pairs x 3 futures a call
    assert torch.equal(states, data.observations[:, None].expand(n, m, 2))
    assert torch.allclose(rewards, data.rewards[:, None, None].expand(n, m, 4), atol=0.1)
    assert not torch.equal(rewards[:, 0], rewards[:, 1])  # M distinct samples per pair


def test_dwm_td3bc_with_the_rollout_cache(dwm_checkpoint, hopper_file, tmp_path):
    result = run_script(
        "dwm_td3bc.py", "--dataset-path", hopper_file, "--output-dir", tmp_path, "--checkpoint", dwm_checkpoint,
        "--futures-per-pair", "2", "--num-iterations", "200", "--eval-every", "200", "--eval-episodes", "1",
        "--cache-batch-size", "1024",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (results_path,) = tmp_path.glob("*/results.json")
    results = json.loads(results_path.read_text())
    assert results["config"]["futures_per_pair"] == 2
    assert results["rollout_cache"]["source"] == "sampled"
    assert (
        "caching futures: 1500/1500 pairs" in result.stdout
        and "sampled 2 futures per pair" in result.stdout
    )


def test_feasible_range_and_the_data_s_best_return_on_hand_made_rewards():
    rewards, ends = (
        torch.tensor([1.0, 4.0, 3.0, 1.0]),
        np.array([2, 4]),
    )  # two episodes of two steps
    watch = dwm_td3bc.TargetWatch(rewards, ends, gamma=0.5, bound=False)
    assert (watch.low, watch.high) == (0.0, 8.0)  # 0 is feasible: an episode may end at once
    # returns-to-go: episode 1 (1 + 0.5 * 4, 4) = (3, 4), episode 2 (3 + 0.5 * 1, 1) = (3.5, 1); across the
    # episode boundary step 1 would be 4 + 0.5 * 3.5 = 5.75
    assert watch.data_return_max == 4.0
    assert (
        dwm_td3bc.TargetWatch(torch.tensor([-1.0, 2.0]), np.array([2]), gamma=0.5, bound=False).low
        == -2.0
    )


def test_the_watch_measures_raw_targets_and_the_bound_clips_what_the_critic_sees():
    rewards, ends = (
        torch.tensor([0.5, 2.0]),
        np.array([2]),
    )  # range [0, 4], the data's best return 2
    bounded = dwm_td3bc.TargetWatch(rewards, ends, gamma=0.5, bound=True)
    assert bounded.tolerance == 2.0  # one step's reward span, 2 - 0
    target = torch.tensor([3.0, 30.0, -3.0, -1.0])
    # the critic regresses to these: mean 7/4
    assert torch.equal(bounded(target), torch.tensor([3.0, 4.0, 0.0, 0.0]))
    mean, outside = bounded.check(100)
    # raw: (3 + 30 - 3 - 1) / 4, above the range by more than 2; 30 and -3 lie beyond it by more
    # than 2, -1 by less
    assert mean == pytest.approx(29 / 4) and outside == pytest.approx(2 / 4)
    assert bounded.diverged_at == 100 and bounded.warned_at == 100 and bounded.level() == 2
    assert (
        "DIVERGED at 100" in bounded.alarm()
        and "WARNING at 100: 50.0% of raw targets outside" in bounded.alarm()
    )
    assert bounded.check(200) == (mean, outside)  # no new targets: the last window stands
    report = bounded.report()
    assert report["mean_raw_target"] == pytest.approx(29 / 4) and report["diverged_at"] == 100
    assert report["target_outside_fraction"] == pytest.approx(2 / 4) and report["warned_at"] == 100
    unbounded = dwm_td3bc.TargetWatch(rewards, ends, gamma=0.5, bound=False)
    assert torch.equal(unbounded(target), target)


@pytest.mark.parametrize(
    ("targets", "warned"),
    [
        # 1% outside the range [0, 4] by more than one step's reward span 2, the mean below the
        # data's best return 2
        ([1.0] * 99 + [-2.5], False),
        ([1.0] * 98 + [-2.5] * 2, True),  # 2% outside: the bound changes what is learned
        ([2.0] * 50 + [-1.5] * 50, False),  # half below 0, but within one step's reward of it
        ([2.5] * 100, True),  # all inside the range, but the mean is above the data's best return
        ([1.9] * 100, False),
        ([-0.01] * 100, False),  # a raw mean a hair below 0 (a sparse-reward critic near 0)
        ([5.9] * 100, True),  # the mean above the range's top 4, but by less than 2
    ],
)
def test_the_warning_comes_before_divergence(targets, warned):
    watch = dwm_td3bc.TargetWatch(torch.tensor([0.5, 2.0]), np.array([2]), gamma=0.5, bound=True)
    watch(torch.tensor(targets))
    watch.check(10)
    assert (watch.warned_at == 10) is warned and watch.diverged_at is None
    assert watch.level() == int(warned) and ("WARNING at 10" in watch.alarm()) is warned


def test_divergence_is_a_raw_mean_beyond_the_range_by_more_than_one_step_s_reward():
    for targets, diverged in (([-2.1] * 100, True), ([-1.9] * 100, False), ([6.1] * 100, True)):
        watch = dwm_td3bc.TargetWatch(
            torch.tensor([0.5, 2.0]), np.array([2]), gamma=0.5, bound=True
        )
        watch(torch.tensor(targets))
        watch.check(10)
        assert (watch.diverged_at == 10) is diverged, targets


def far_off_world_model(dwm_checkpoint, path):
    """The tiny DWM, but every state it imagines lies 10,000 times farther out than the data's."""
    checkpoint = torch.load(dwm_checkpoint, weights_only=True)
    for name in ("state_quantiles", "state_std"):  # whichever normalizer it uses
        checkpoint["model"][name] *= 1e4
    torch.save(checkpoint, path)
    return path


@pytest.mark.parametrize("bound", ["none", "data"])
def test_alarm_on_a_diverging_run_with_the_bound_on_or_off(
    dwm_checkpoint, hopper_file, tmp_path, bound
):
    checkpoint = far_off_world_model(dwm_checkpoint, tmp_path / "far.pt")
    result = run_script(
        "dwm_td3bc.py", "--dataset-path", hopper_file, "--output-dir", tmp_path, "--checkpoint", checkpoint,
        "--target-bound", bound, "--num-iterations", "100", "--log-every", "25", "--eval-every", "100",
        "--eval-episodes", "1", "--batch-size", "32",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    (results_path,) = tmp_path.glob("*/results.json")
    results = json.loads(results_path.read_text())
    low, high = results["feasible_target_range"]
    # the bound clips the critic's targets, but the alarm sees the raw ones: the run diverged either way
    assert results["diverged"] and results["diverged_at"] == 25 and results["warned_at"] == 25
    assert "DIVERGED at 25" in result.stdout and "WARNING at 25" in result.stdout
    width = high - low

    def far_outside(mean_target):  # more than five times the range's width beyond one of its ends
        return mean_target < low - 5 * width or mean_target > high + 5 * width

    assert far_outside(results["mean_raw_target"]) and results["target_outside_fraction"] > 0.5
    assert all(far_outside(e["mean_raw_target"]) for e in results["evaluations"])
    events = EventAccumulator(str(results_path.parent)).Reload()
    assert [event.value for event in events.Scalars("charts/alarm")] == [2, 2, 2, 2]
    # with the bound both Q_i regress to targets inside the range, where Q starts: each MSE is below width^2
    critic_loss = events.Scalars("losses/critic")[-1].value
    if bound == "data":
        assert critic_loss < 2 * width**2
    else:
        assert critic_loss > 2 * width**2


def test_a_cached_future_is_a_fresh_one_in_distribution(dwm_checkpoint, hopper_file, tmp_path):
    """The cache's M futures of a pair and futures sampled on the fly for it are draws of one distribution."""
    dataset = dwm_td3bc.load_dataset("hopper-medium-v2", str(hopper_file), "unused", "Hopper-v4")
    model = dwm_td3bc.load_dwm_checkpoint(dwm_checkpoint, dataset, torch.device("cpu"))
    pairs = np.arange(0, 1500, 300)  # five pairs from different episodes
    data = dwm_td3bc.Transitions(
        *(torch.as_tensor(x[pairs]) for x in (dataset.observations, dataset.actions, dataset.rewards)),
        torch.as_tensor(dataset.next_observations[pairs]), torch.ones(len(pairs)),
    )  # fmt: skip
    m = 400
    args = dwm_td3bc.Args(futures_per_pair=m, cache_batch_size=1000, output_dir=str(tmp_path))

    def rollout(batch):
        g_eval = torch.full_like(batch.rewards, 0.7)
        return dwm_td3bc.sample_futures(model, batch.observations, batch.actions, g_eval, 1.2)

    cache, _ = dwm_td3bc.rollout_cache(rollout, data, dwm_checkpoint, {}, args)
    per_pair = [dwm_td3bc.Futures(*(x[i] for x in cache)) for i in range(len(pairs))]
    steps = [dwm_td3bc.target_steps(futures, 5) for futures in per_pair]  # as the loop reads them
    cached_rewards, _, cached_states = (torch.stack(parts) for parts in zip(*steps))
    for i in range(len(pairs)):  # on the fly: m draws for pair i alone
        alone = dwm_td3bc.Transitions(
            *(column[i : i + 1].expand(m, *column.shape[1:]) for column in data)
        )
        rewards, _, states = dwm_td3bc.target_steps(rollout(alone), 5)
        for cached, fresh in ((cached_rewards[i], rewards), (cached_states[i], states)):
            tolerance = 5 * ((cached.var(0) + fresh.var(0)) / m).sqrt() + 1e-5
            assert ((cached.mean(0) - fresh.mean(0)).abs() <= tolerance).all()
            assert torch.allclose(
                cached.std(0), fresh.std(0), rtol=0.5, atol=1e-4
            )  # heavy tails: std varies
    # the pairs' futures differ, so a cache that mixed pairs up would fail the comparison above
    spread = (cached_states.mean(1)[1:] - cached_states.mean(1)[:-1]).abs().amax(1)
    assert (spread > 5 * (2 * cached_states.var(1).amax(1)[1:] / m).sqrt()).all()
