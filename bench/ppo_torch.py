#!/usr/bin/env python3
"""The MAPPO/IPPO update of learner/benches/ppo_update.rs, in PyTorch (CPU), for comparison.

EPyMARL's PPOLearner.train at the task's shapes: 10 episodes x 50 transitions (51
observation steps) x 3 agents, policy = RNNAgent (obs 73 + 3 ids -> fc 64 -> GRUCell 64 ->
fc 10 logits, masked softmax), critic = 3-layer MLP of 64 on state 219 + 3 ids (MAPPO) or
obs 73 + 3 ids (IPPO), 5-step returns from a target critic, reward standardisation, 4 epochs
of (critic step, policy step) over the whole batch, PPO clip 0.2, entropy 0.001, Adam lr 3e-4
for each, grad-norm clip 10, soft target update 0.01. The behaviour log-probabilities are
given (as the Rust learner receives them with the transitions), and the n-step targets are
computed with whole-tensor shifts rather than EPyMARL's Python loop over t, so PyTorch is
timed on the same work, done its fastest way. Inputs are binary with the simulator's
density (27% non-zero).

usage: python3 bench/ppo_torch.py [ITERS]    (needs `pip install torch`; not part of CI)
"""
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

# The agent network is QMIX's, shapes and all (fc 64 -> GRUCell 64 -> fc 10).
from qmix_torch import A, H, RNNAgent

B, T, N, OBS, S, CH = 10, 50, 3, 73, 219, 64
EPOCHS, NSTEP, GAMMA, CLIP, ENT, LR, TAU = 4, 5, 0.99, 0.2, 0.001, 3e-4, 0.01


class Critic(nn.Module):
    def __init__(self, inp):
        super().__init__()
        self.fc1 = nn.Linear(inp, CH)
        self.fc2 = nn.Linear(CH, CH)
        self.fc3 = nn.Linear(CH, 1)

    def forward(self, x):
        return self.fc3(F.relu(self.fc2(F.relu(self.fc1(x))))).squeeze(-1)


def unroll(agent, inputs):
    h = torch.zeros(B * N, H)
    outs = []
    for t in range(T + 1):
        q, h = agent(inputs[:, t].reshape(B * N, -1), h)
        outs.append(q.view(B, N, A))
    return torch.stack(outs, dim=1)  # B x (T+1) x N x A


def nstep_targets(rewards, values, mask):
    """G_t = sum_{k<n} g^k r_{t+k} + g^n V_{t+n}, cut at the batch end (all episodes run to T)."""
    g = torch.zeros_like(rewards)
    for k in range(NSTEP):
        g[:, : T - k] += (GAMMA**k) * rewards[:, k:] * mask[:, k:]
    g[:, : T - NSTEP] += (GAMMA**NSTEP) * values[:, NSTEP:T]
    for t in range(T - NSTEP, T):
        g[:, t] += (GAMMA ** (T - t)) * values[:, T]
    return g


def main():
    iters = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    torch.manual_seed(0)
    obs = (torch.rand(B, T + 1, N, OBS) < 0.27).float()
    ids = torch.eye(N).expand(B, T + 1, N, N)
    inputs = torch.cat([obs, ids], dim=-1)
    states = (torch.rand(B, T + 1, S) < 0.27).float()
    avail = torch.rand(B, T + 1, N, A) < 0.5
    avail[..., 0] = True
    actions = torch.multinomial(avail[:, :T].reshape(-1, A).float(), 1).view(B, T, N, 1)
    rewards = torch.rand(B, T) * 4.0
    mask = torch.ones(B, T, N)
    for kind in ["mappo", "ippo"]:
        if kind == "mappo":
            critic_in = torch.cat([states.unsqueeze(2).expand(B, T + 1, N, S), ids], dim=-1)
        else:
            critic_in = inputs
        for threads in [1, 2]:
            torch.set_num_threads(threads)
            agent = RNNAgent(OBS + N)
            critic = Critic(critic_in.shape[-1])
            target = Critic(critic_in.shape[-1])
            target.load_state_dict(critic.state_dict())
            opt_a = torch.optim.Adam(agent.parameters(), lr=LR)
            opt_c = torch.optim.Adam(critic.parameters(), lr=LR)
            with torch.no_grad():
                logits = unroll(agent, inputs)[:, :T].masked_fill(~avail[:, :T], -1e10)
                pi = F.softmax(logits, dim=-1)
                old_logp = torch.log(pi.gather(3, actions).squeeze(3) + 1e-10)
            mean, var, count = 0.0, 1.0, 1e-4
            times = []
            for i in range(iters + 3):
                t0 = time.perf_counter()
                # Reward standardisation (running mean/var, EPyMARL's RunningMeanStd).
                bm, bv, bc = rewards.mean().item(), rewards.var(unbiased=False).item(), rewards.numel()
                delta, tot = bm - mean, count + bc
                var = (var * count + bv * bc + delta**2 * count * bc / tot) / tot
                mean, count = mean + delta * bc / tot, tot
                r = ((rewards - mean) / var**0.5).unsqueeze(-1).expand(B, T, N)
                with torch.no_grad():
                    vbar = target(critic_in)
                    g = nstep_targets(r, vbar, mask)
                for _ in range(EPOCHS):
                    v = critic(critic_in[:, :T])
                    td = (g - v) * mask
                    closs = (td**2).sum() / mask.sum()
                    adv = td.detach()
                    opt_c.zero_grad()
                    closs.backward()
                    torch.nn.utils.clip_grad_norm_(critic.parameters(), 10.0)
                    opt_c.step()
                    logits = unroll(agent, inputs)[:, :T].masked_fill(~avail[:, :T], -1e10)
                    pi = F.softmax(logits, dim=-1)
                    logp = torch.log(pi.gather(3, actions).squeeze(3) + 1e-10)
                    ratio = torch.exp(logp - old_logp)
                    surr = torch.min(ratio * adv, torch.clamp(ratio, 1 - CLIP, 1 + CLIP) * adv)
                    entropy = -(pi * torch.log(pi + 1e-10)).sum(-1)
                    ploss = -((surr + ENT * entropy) * mask).sum() / mask.sum()
                    opt_a.zero_grad()
                    ploss.backward()
                    torch.nn.utils.clip_grad_norm_(agent.parameters(), 10.0)
                    opt_a.step()
                with torch.no_grad():
                    for tp, p in zip(target.parameters(), critic.parameters()):
                        tp.mul_(1 - TAU).add_(TAU * p)
                if i >= 3:
                    times.append((time.perf_counter() - t0) * 1e3)
            print(
                f"{kind}: torch {torch.__version__}, {threads} thread(s): "
                f"median {statistics.median(times):.2f} ms per update ({iters} updates)"
            )


if __name__ == "__main__":
    main()
