#!/usr/bin/env python3
"""The QMIX update of learner/benches/qmix_update.rs, in PyTorch (CPU), for comparison.

EPyMARL's QLearner.train at the task's shapes: 32 episodes x 50 transitions (51
observation steps) x 3 agents, agent input obs 73 + 3 ids, state 219, RNNAgent
(fc 64 -> GRUCell 64 -> fc 10), QMixer (embed 32, 2-layer hypernetworks of 64),
double Q with available-action masks, masked TD loss, Adam lr 1e-3, grad-norm clip 10.
Inputs are binary with the simulator's density (27% non-zero).

usage: python3 bench/qmix_torch.py [ITERS]    (needs `pip install torch`; not part of CI)
"""
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

B, T, N, OBS, S, A, H, E, HYP = 32, 50, 3, 73, 219, 10, 64, 32, 64


class RNNAgent(nn.Module):
    def __init__(self, inp):
        super().__init__()
        self.fc1 = nn.Linear(inp, H)
        self.rnn = nn.GRUCell(H, H)
        self.fc2 = nn.Linear(H, A)

    def forward(self, x, h):
        h = self.rnn(F.relu(self.fc1(x)), h)
        return self.fc2(h), h


class QMixer(nn.Module):
    def __init__(self):
        super().__init__()
        self.hyper_w_1 = nn.Sequential(nn.Linear(S, HYP), nn.ReLU(), nn.Linear(HYP, E * N))
        self.hyper_w_final = nn.Sequential(nn.Linear(S, HYP), nn.ReLU(), nn.Linear(HYP, E))
        self.hyper_b_1 = nn.Linear(S, E)
        self.V = nn.Sequential(nn.Linear(S, E), nn.ReLU(), nn.Linear(E, 1))

    def forward(self, qs, states):
        bs = qs.size(0)
        states = states.reshape(-1, S)
        qs = qs.view(-1, 1, N)
        w1 = torch.abs(self.hyper_w_1(states)).view(-1, N, E)
        b1 = self.hyper_b_1(states).view(-1, 1, E)
        hidden = F.elu(torch.bmm(qs, w1) + b1)
        w_final = torch.abs(self.hyper_w_final(states)).view(-1, E, 1)
        v = self.V(states).view(-1, 1, 1)
        return (torch.bmm(hidden, w_final) + v).view(bs, -1, 1)


def unroll(agent, inputs):
    h = torch.zeros(B * N, H)
    outs = []
    for t in range(T + 1):
        q, h = agent(inputs[:, t].reshape(B * N, -1), h)
        outs.append(q.view(B, N, A))
    return torch.stack(outs, dim=1)  # B, T+1, N, A


def main():
    iters = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    g = torch.Generator().manual_seed(1)
    inp = OBS + N
    obs = (torch.rand(B, T + 1, N, OBS, generator=g) < 0.27).float()
    ids = torch.eye(N).expand(B, T + 1, N, N)
    inputs = torch.cat([obs, ids], dim=-1)
    state = (torch.rand(B, T + 1, S, generator=g) < 0.27).float()
    avail = torch.rand(B, T + 1, N, A, generator=g) < 0.5
    avail[..., 0] = True
    actions = torch.multinomial(avail[:, :T].reshape(-1, A).float(), 1, generator=g).view(B, T, N, 1)
    rewards = torch.rand(B, T, 1, generator=g) * 4
    terminated = torch.zeros(B, T, 1)
    terminated[::2, -1] = 1
    mask = torch.ones(B, T, 1)

    for threads in (1, 2):
        torch.set_num_threads(threads)
        agent, target_agent = RNNAgent(inp), RNNAgent(inp)
        mixer, target_mixer = QMixer(), QMixer()
        target_agent.load_state_dict(agent.state_dict())
        target_mixer.load_state_dict(mixer.state_dict())
        params = list(agent.parameters()) + list(mixer.parameters())
        opt = torch.optim.Adam(params, lr=1e-3)

        def update():
            mac_out = unroll(agent, inputs)
            chosen = torch.gather(mac_out[:, :-1], dim=3, index=actions).squeeze(3)
            with torch.no_grad():
                target_out = unroll(target_agent, inputs)[:, 1:]
                detach = mac_out.clone().detach()
                detach[avail == 0] = -9999999
                cur_max = detach[:, 1:].max(dim=3, keepdim=True)[1]
                target_max = torch.gather(target_out, 3, cur_max).squeeze(3)
                target_tot = target_mixer(target_max, state[:, 1:])
            chosen_tot = mixer(chosen, state[:, :-1])
            targets = rewards + 0.99 * (1 - terminated) * target_tot
            td = (chosen_tot - targets.detach()) * mask
            loss = (td ** 2).sum() / mask.sum()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()

        for _ in range(3):
            update()
        ms = []
        for _ in range(iters):
            t0 = time.perf_counter()
            update()
            ms.append((time.perf_counter() - t0) * 1e3)
        ms.sort()
        p90 = ms[round((len(ms) - 1) * 0.9)]
        print(f"torch {torch.__version__} threads {threads}: median {statistics.median(ms):.2f} ms/update, p90 {p90:.2f} ms ({iters} updates)")


if __name__ == "__main__":
    main()
