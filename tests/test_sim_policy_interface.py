"""Every task is learnable through the policy's interface at least by its own expert: deciding
only at the start of each chunk of the task's `execute_tokens` (as a policy plays its chunk
open-loop), the expert still meets the task's criteria on fixed seeds. And the audit that set
those numbers bites: Hugging's expert held 16 tokens squeezes past the gentle limit."""

from __future__ import annotations

import pytest

from univlat.sim.env import G1SkinEnv, SimSettings
from univlat.sim.evaluate import EVAL_SEED
from univlat.sim.rollout import ChunkedExpertController, run_episode
from univlat.sim.tasks import TASKS, make_task


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_expert_succeeds_deciding_once_per_chunk(name):
    task = make_task(name)
    env = G1SkinEnv(task, SimSettings(camera=False))
    result = run_episode(env, ChunkedExpertController(task.execute_tokens), EVAL_SEED).result
    assert result.success, (name, task.execute_tokens, result.reason)


@pytest.mark.slow
def test_hugging_is_not_learnable_with_16_token_chunks():
    env = G1SkinEnv(make_task("hugging"), SimSettings(camera=False))
    result = run_episode(env, ChunkedExpertController(16), EVAL_SEED).result
    assert not result.success and "gentle" in result.reason


def test_the_evaluation_plays_the_tasks_own_chunk_length_unless_told():
    from univlat.sim.evaluate import EvalSettings

    assert EvalSettings(task="hugging").execute is None  # resolved per task in the workers
    assert {n: make_task(n).execute_tokens for n in TASKS} == {
        "backtap": 16, "sweeping": 16, "basket": 16, "hugging": 2, "cleanup": 8}
