//! The obviously-correct QMIX loss: plain f64 loops, one episode and one agent
//! at a time, the way EPyMARL's `QLearner.train` reads. Tests check the fast
//! path in `qmix.rs` against it (same weights, same batch → same loss).

use fairgne_core::qnet::AgentLayout;

use crate::qmix::QmixLayout;
use crate::recurrent::Batch;

/// `x·W + b` with `W` stored input-major (`rows = x.len()`, `cols = b.len()`).
pub fn lin(w: &[f64], b: &[f64], x: &[f64]) -> Vec<f64> {
    let cols = b.len();
    (0..cols)
        .map(|j| {
            b[j] + x
                .iter()
                .enumerate()
                .map(|(i, xi)| xi * w[i * cols + j])
                .sum::<f64>()
        })
        .collect()
}

/// Column block `[c0, c0 + width)` of an input-major weight with `cols` columns.
fn block(w: &[f64], rows: usize, cols: usize, c0: usize, width: usize) -> Vec<f64> {
    (0..rows)
        .flat_map(|i| (0..width).map(move |j| w[i * cols + c0 + j]))
        .collect()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The agent network's outputs (Q-values, or MAPPO's logits) `[t][b][a][action]` for every
/// observation step.
pub fn agent_q(l: &AgentLayout, p: &[f64], batch: &Batch<f64>) -> Vec<Vec<Vec<Vec<f64>>>> {
    let d = l.dims;
    let (n, h, inp) = (d.n_agents, d.hidden, d.input_dim());
    let (b_n, t1) = (batch.episodes, batch.steps + 1);
    let mut out = vec![vec![vec![Vec::new(); n]; b_n]; t1];
    for b in 0..b_n {
        for a in 0..n {
            let mut hid = vec![0.0; h];
            for t in 0..t1 {
                let row = (t * b_n + b) * n + a;
                let x = &batch.inputs[row * inp..(row + 1) * inp];
                let a1: Vec<f64> = lin(l.fc1_w.of(p), l.fc1_b.of(p), x)
                    .into_iter()
                    .map(|v| v.max(0.0))
                    .collect();
                let gi = lin(l.w_ih.of(p), l.b_ih.of(p), &a1);
                let gh = lin(l.w_hh.of(p), l.b_hh.of(p), &hid);
                let new: Vec<f64> = (0..h)
                    .map(|j| {
                        let r = sigmoid(gi[j] + gh[j]);
                        let z = sigmoid(gi[h + j] + gh[h + j]);
                        let nn = (gi[2 * h + j] + r * gh[2 * h + j]).tanh();
                        (1.0 - z) * nn + z * hid[j]
                    })
                    .collect();
                hid = new;
                out[t][b][a] = lin(l.fc2_w.of(p), l.fc2_b.of(p), &hid);
            }
        }
    }
    out
}

/// EPyMARL `QMixer.forward` for one state and the agents' chosen Q-values.
pub fn mixer(layout: &QmixLayout, p: &[f64], state: &[f64], q: &[f64]) -> f64 {
    let ml = &layout.mixer;
    let md = ml.dims;
    let (s, e, hy, n) = (md.state_dim, md.embed, md.hypernet, md.n_agents);
    let win = md.hyper_in_width();
    let w_in = ml.hyper_in_w.of(p);
    let b_in = ml.hyper_in_b.of(p);
    let relu = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|x| x.max(0.0)).collect() };
    // hyper_w_1 = Linear(S, 64) → ReLU → Linear(64, n·E)
    let h1 = relu(lin(&block(w_in, s, win, 0, hy), &b_in[0..hy], state));
    let w1: Vec<f64> = lin(ml.w1_w.of(p), ml.w1_b.of(p), &h1)
        .into_iter()
        .map(f64::abs)
        .collect();
    // hyper_b_1 = Linear(S, E)
    let b1 = lin(&block(w_in, s, win, hy, e), &b_in[hy..hy + e], state);
    // hyper_w_final = Linear(S, 64) → ReLU → Linear(64, E)
    let h2 = relu(lin(
        &block(w_in, s, win, hy + e, hy),
        &b_in[hy + e..2 * hy + e],
        state,
    ));
    let w2: Vec<f64> = lin(ml.w2_w.of(p), ml.w2_b.of(p), &h2)
        .into_iter()
        .map(f64::abs)
        .collect();
    // V = Linear(S, E) → ReLU → Linear(E, 1)
    let hv = relu(lin(
        &block(w_in, s, win, 2 * hy + e, e),
        &b_in[2 * hy + e..],
        state,
    ));
    let v = lin(ml.v_w.of(p), ml.v_b.of(p), &hv)[0];
    let mut qtot = v;
    for k in 0..e {
        let pre = b1[k] + (0..n).map(|a| q[a] * w1[a * e + k]).sum::<f64>();
        let hid = if pre > 0.0 { pre } else { pre.exp() - 1.0 };
        qtot += hid * w2[k];
    }
    qtot
}

/// The masked TD loss, computed naively; also returns the targets y (`T × B`).
pub fn loss(
    layout: &QmixLayout,
    p: &[f64],
    tp: &[f64],
    batch: &Batch<f64>,
    gamma: f64,
    double_q: bool,
) -> (f64, Vec<f64>) {
    let d = layout.agent.dims;
    let (n, na, s) = (d.n_agents, d.n_actions, layout.mixer.dims.state_dim);
    let (b_n, tt) = (batch.episodes, batch.steps);
    let q_on = agent_q(&layout.agent, p, batch);
    let q_tg = agent_q(&layout.agent, tp, batch);
    let (mut sq, mut msum) = (0.0, 0.0);
    let mut ys = vec![0.0; tt * b_n];
    for t in 0..tt {
        for b in 0..b_n {
            let m = t * b_n + b;
            let chosen: Vec<f64> = (0..n)
                .map(|a| q_on[t][b][a][batch.actions[m * n + a] as usize])
                .collect();
            let next: Vec<f64> = (0..n)
                .map(|a| {
                    let row = ((t + 1) * b_n + b) * n + a;
                    let avail = &batch.avail[row * na..(row + 1) * na];
                    let sel = if double_q {
                        &q_on[t + 1][b][a]
                    } else {
                        &q_tg[t + 1][b][a]
                    };
                    let mut best: Option<usize> = None;
                    for u in 0..na {
                        if avail[u] && best.is_none_or(|bu| sel[u] > sel[bu]) {
                            best = Some(u);
                        }
                    }
                    q_tg[t + 1][b][a][best.unwrap_or(0)]
                })
                .collect();
            let qtot = mixer(layout, p, &batch.states[m * s..(m + 1) * s], &chosen);
            let qnext = mixer(
                layout,
                tp,
                &batch.states[(m + b_n) * s..(m + b_n + 1) * s],
                &next,
            );
            let y = batch.rewards[m] + gamma * (1.0 - batch.terminated[m]) * qnext;
            ys[m] = y;
            let delta = (qtot - y) * batch.mask[m];
            sq += delta * delta;
            msum += batch.mask[m];
        }
    }
    (sq / msum.max(1.0), ys)
}
