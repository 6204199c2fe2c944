#!/usr/bin/env bash
# EPyMARL's QMIX, MAPPO or IPPO (ALGO) against `fairgne train --in-process` on the hospital:
# the same N env steps, the same hyperparameters (fairgne's built-in `$ALGO` config, read
# back from its run's config.toml and mapped to EPyMARL's $ALGO.yaml keys; what does not map
# is refused by name), each with the runner its users run it with (QMIX: the episode
# runner; MAPPO/IPPO: mappo.yaml's `runner: parallel` of `batch_size_run` = the PPO batch
# environments, in worker processes whose CPU time counts), evaluation included, one
# thread each, alternated ROUNDS times (the order flips every round). Prints each run's
# wall and CPU time (user + sys), env steps/s (training steps / wall), updates and
# evaluations, then the medians and the ratios EPyMARL / fairgne.
#
# EPyMARL runs its own src/main.py, unmodified but for the documented REGISTRY entry and
# hospital.yaml (fairgne.epymarl), in a temporary copy: the REGISTRY way, so EPyMARL's QMIX
# gets the action masks as fairgne's does (gymma reads none). Its updates are counted by
# python/tests/epymarl_probe.py, which runs main.py unchanged in the same process.
#
# usage: bench/epymarl_vs_fairgne.sh [N_STEPS]      (default 50000)
#   EPYMARL=DIR   EPyMARL at cbc38c0 (default ../shared/third_party/epymarl-cbc38c0)
#   VENV=DIR      the venv (default target/epymarl-venv, as scripts/test-epymarl makes it:
#                 python/requirements-epymarl.txt, i.e. PyPI's torch, run on the CPU, and
#                 fairgne from target/wheels/ or, without one there, `pip install ./python`)
#   FAIRGNE=PATH  the fairgne binary (default target/release/fairgne; not built here)
#   ROUNDS=K      (default 3)
#   ALGO=qmix|mappo|ippo  (default qmix)
# Not part of CI. On a shared machine compare rounds, not single runs.
set -euo pipefail
n=${1:-50000}
rounds=${ROUNDS:-3}
algo=${ALGO:-qmix}
case $algo in qmix | mappo | ippo) ;; *) echo "ALGO must be qmix, mappo or ippo, got $algo" >&2; exit 1 ;; esac
cd "$(dirname "$0")/.."
repo=$PWD
epymarl=${EPYMARL:-$repo/../shared/third_party/epymarl-cbc38c0}
venv=${VENV:-target/epymarl-venv}
fairgne=${FAIRGNE:-target/release/fairgne}
[ -f "$epymarl/src/main.py" ] || { echo "EPyMARL not found at $epymarl (set EPYMARL=DIR)" >&2; exit 1; }
[ -x "$fairgne" ] || { echo "no fairgne binary at $fairgne (cargo build --release -p fairgne, or FAIRGNE=PATH)" >&2; exit 1; }

if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
py=$(cd "$venv" && pwd)/bin/python
"$py" -m pip install -q --disable-pip-version-check -r python/requirements-epymarl.txt
if ! "$py" -c 'import fairgne.epymarl' 2>/dev/null; then
    wheel=$(ls target/wheels/fairgne-*.whl 2>/dev/null | head -1 || true)
    if [ -n "$wheel" ]; then
        "$py" -m pip install -q --disable-pip-version-check --no-deps "$wheel"
    else
        "$py" -m pip install -q --disable-pip-version-check ./python
    fi
fi

work=$(mktemp -d "${TMPDIR:-/tmp}/epymarl-bench.XXXXXX")
trap 'rm -rf "$work"' EXIT
cp -r "$epymarl" "$work/epymarl"
chmod -R u+w "$work/epymarl"
rm -rf "$work/epymarl/results"
"$py" -c 'import fairgne.epymarl as e; print(e.REGISTRY_SNIPPET)' >>"$work/epymarl/src/envs/__init__.py"
"$py" -c 'import fairgne.epymarl as e; print(e.HOSPITAL_YAML, end="")' >"$work/epymarl/src/config/envs/hospital.yaml"
pypath=${PYTHONPATH:-}
if ! "$py" -c 'import smaclite' 2>/dev/null; then
    # EPyMARL's src/envs/__init__.py imports smaclite unconditionally; it is not on PyPI.
    mkdir -p "$work/stubs/smaclite"
    echo '"""Stand-in: EPyMARL imports smaclite unconditionally; SMAClite is not used."""' \
        >"$work/stubs/smaclite/__init__.py"
    pypath=$work/stubs${pypath:+:$pypath}
fi

# fairgne's resolved qmix config (every default written out), mapped to EPyMARL's keys.
"$fairgne" train --in-process --config "$algo" --threads 1 --t-max 1 --quiet --run-dir "$work/config" >/dev/null 2>&1
"$py" - "$work/config/config.toml" "$algo" >"$work/epymarl-args" <<'EOF'
import sys, tomllib

c = tomllib.load(open(sys.argv[1], "rb"))
algo = sys.argv[2]
run, sc = c["run"], c["scenario"]
def fail(why):
    sys.exit(f"bench: fairgne's {algo} config does not map to EPyMARL: {why}")
if c["algorithm"]["kind"] != algo or c["shaping"]["mode"] != "none":
    fail(f"EPyMARL has plain {algo} only")
q = c["qmix"] if algo == "qmix" else c["ppo"]
if (q["adam_beta1"], q["adam_beta2"], q["adam_eps"]) != (0.9, 0.999, 1e-8):
    fail("EPyMARL's Adam has torch's default betas and eps")
defaults = dict(energy_cost=3, energy_max=3, energy_recharge=1, n_breaths=2, n_compressions=3)
if any(sc[k] != v for k, v in defaults.items()):
    fail("HospitalEnv takes team, task, workload, extras and episode_limit only")
b = lambda v: "True" if v else "False"
common = [
    f"test_interval={run['eval_every']}", f"test_nepisode={run['eval_episodes']}",
    f"seed={run['seed']}",
    f"log_interval={run['eval_every']}", f"runner_log_interval={run['eval_every']}",
    f"learner_log_interval={run['eval_every']}",
    f"env_args.team={sc['team']}", f"env_args.task={sc['task']}", f"env_args.workload={sc['workload']}",
    f"env_args.extras={b(sc['extras'])}", f"env_args.episode_limit={sc['episode_limit']}",
    f"env_args.truncation_as_terminal={b(q['truncation_as_terminal'])}",
    "use_cuda=False", "use_tensorboard=False", "save_model=False",
]
if algo != "qmix":
    # EPyMARL's ppo_learner: one Adam per network at `lr`, soft target critic at
    # target_update_interval_or_tau (<= 1), n-step returns, whole-batch epochs.
    if q["hidden_dim"] != q["critic_hidden_dim"]:
        fail("EPyMARL's critic takes the agent's hidden_dim")
    if q["eval_policy"] != "sample":
        fail("EPyMARL's soft_policies selector samples in test mode too")
    if not 0 < q["target_tau"] < 1:
        fail("target_update_interval_or_tau <= 1 is a soft update")
    ppo = [
        f"lr={q['lr']}", f"hidden_dim={q['hidden_dim']}", f"gamma={q['gamma']}",
        f"grad_norm_clip={q['grad_norm_clip']}", f"epochs={q['epochs']}",
        f"eps_clip={q['eps_clip']}", f"entropy_coef={q['entropy_coef']}",
        f"q_nstep={q['q_nstep']}", f"target_update_interval_or_tau={q['target_tau']}",
        f"standardise_rewards={b(q['standardise_rewards'])}", "standardise_returns=False",
        f"batch_size={q['batch_size']}", f"buffer_size={q['batch_size']}",
        "agent=rnn", "use_rnn=True", "obs_agent_id=True", "obs_last_action=False",
        "obs_individual_obs=False", "action_selector=soft_policies", "mask_before_softmax=True",
        f"critic_type={'cv_critic' if algo == 'mappo' else 'ac_critic'}",
        # As mappo.yaml/ippo.yaml run it: one env per episode of the batch, in parallel.
        "runner=parallel", f"batch_size_run={q['batch_size']}",
    ]
    print("\n".join(ppo + common))
    sys.exit(0)
args = [
    f"lr={q['lr']}", f"batch_size={q['batch_size']}", f"buffer_size={q['buffer_size']}",
    f"target_update_interval_or_tau={q['target_update_interval']}",  # hard copy every N updates
    f"epsilon_start={q['epsilon_start']}", f"epsilon_finish={q['epsilon_finish']}",
    f"epsilon_anneal_time={q['epsilon_anneal_time']}", f"gamma={q['gamma']}",
    f"double_q={b(q['double_q'])}", f"grad_norm_clip={q['grad_norm_clip']}",
    # fairgne's agent: obs || one_hot(id) -> fc -> GRUCell -> fc; QMixer with 2-layer hypernets.
    "agent=rnn", "use_rnn=True", f"hidden_dim={q['hidden_dim']}", "obs_agent_id=True",
    f"obs_last_action={b(q['obs_last_action'])}", "obs_individual_obs=False",
    "mixer=qmix", f"mixing_embed_dim={q['mixing_embed_dim']}", "hypernet_layers=2",
    f"hypernet_embed={q['hypernet_embed']}",
    # fairgne's QMIX standardises nothing (EPyMARL's qmix.yaml standardises rewards).
    "standardise_rewards=False", "standardise_returns=False",
    f"evaluation_epsilon={run['eval_epsilon']}",
    "runner=episode", "batch_size_run=1",
]
print("\n".join(args + common))
EOF
mapfile -t epy_args <"$work/epymarl-args"
echo "ALGO=$algo, N=$n env steps, $rounds rounds; EPyMARL at $epymarl; fairgne $fairgne ($("$fairgne" --version))"
echo "EPyMARL args: ${epy_args[*]}"

TIMEFORMAT='%R %U %S'
run_epymarl() { # round -> "wall cpu t_env updates evals threads"
    local r=$1 t
    t=$( { time (cd "$work/epymarl" && OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH=$pypath \
        "$py" "$repo/python/tests/epymarl_probe.py" "$work/probe-$r.json" src/main.py \
        --config="$algo" --env-config=hospital with "${epy_args[@]}" "t_max=$n" \
        >"$work/epymarl-$r.log" 2>&1) ; } 2>&1 ) || { tail -30 "$work/epymarl-$r.log" >&2; exit 1; }
    "$py" - "$work/probe-$r.json" "$t" <<'EOF'
import json, sys
p = json.load(open(sys.argv[1]))
wall, user, sys_ = map(float, sys.argv[2].split())
tests = sum(e["test"] for e in p["episodes"])
print(wall, user + sys_, p["t_env"], p["updates"], tests, p["torch_threads"], p["t_env"] / wall)
EOF
}
run_fairgne() {
    local r=$1 t
    t=$( { time (OMP_NUM_THREADS=1 "$fairgne" train --in-process --config "$algo" --threads 1 --t-max "$n" \
        --quiet --run-dir "$work/fairgne-$r" >"$work/fairgne-$r.log" 2>&1) ; } 2>&1 ) ||
        { tail -30 "$work/fairgne-$r.log" >&2; exit 1; }
    "$py" - "$work/fairgne-$r" "$t" <<'EOF'
import json, sys, tomllib
lines = [json.loads(l) for l in open(sys.argv[1] + "/metrics.jsonl")]
threads = tomllib.load(open(sys.argv[1] + "/config.toml", "rb"))["qmix"]["threads"]
wall, user, sys_ = map(float, sys.argv[2].split())
evals = sum(len(l["eval"]["length"]) for l in lines if "eval" in l)
print(wall, user + sys_, lines[-1]["env_steps"], lines[-1]["updates"], evals, threads, lines[-1]["env_steps"] / wall)
EOF
}
show() { # name "wall cpu steps updates evals threads"
    local w c s u ev th
    read -r w c s u ev th _ <<<"$2"
    awk -v n="$1" -v w="$w" -v c="$c" -v s="$s" -v u="$u" -v e="$ev" -v th="$th" 'BEGIN {
        printf "  %-8s wall %8.1f s  CPU %8.1f s (%.2f of wall)  %6d steps  %7.0f steps/s  %5d updates  %4d eval episodes  %s thread(s)\n",
               n, w, c, c / w, s, s / w, u, e, th }'
}

epy=() ours=()
for r in $(seq 1 "$rounds"); do
    if [ $((r % 2)) -eq 1 ]; then
        e=$(run_epymarl "$r"); f=$(run_fairgne "$r")
    else
        f=$(run_fairgne "$r"); e=$(run_epymarl "$r")
    fi
    epy+=("$e"); ours+=("$f")
    echo "round $r:"
    show EPyMARL "$e"
    show fairgne "$f"
    read -r ew ec _ <<<"$e"
    read -r fw fc _ <<<"$f"
    awk -v a="$ew" -v b="$fw" -v c="$ec" -v d="$fc" 'BEGIN {
        printf "  ratio EPyMARL/fairgne: wall %.1fx, CPU %.1fx\n", a / b, c / d }'
done

median() { sort -g | awk '{ a[NR] = $1 } END { print (NR % 2) ? a[(NR + 1) / 2] : (a[NR / 2] + a[NR / 2 + 1]) / 2 }'; }
col() { local i=$1; shift; printf '%s\n' "$@" | awk -v i="$i" '{ print $i }' | median; }
mew=$(col 1 "${epy[@]}"); mec=$(col 2 "${epy[@]}"); mes=$(col 7 "${epy[@]}"); meu=$(col 4 "${epy[@]}")
mfw=$(col 1 "${ours[@]}"); mfc=$(col 2 "${ours[@]}"); mfs=$(col 7 "${ours[@]}"); mfu=$(col 4 "${ours[@]}")
echo "medians over $rounds round(s), N=$n:"
awk -v ew="$mew" -v ec="$mec" -v es="$mes" -v eu="$meu" -v fw="$mfw" -v fc="$mfc" -v fs="$mfs" -v fu="$mfu" 'BEGIN {
    printf "  EPyMARL  wall %.1f s, CPU %.1f s, %.0f env steps/s, %d updates\n", ew, ec, es, eu
    printf "  fairgne  wall %.1f s, CPU %.1f s, %.0f env steps/s, %d updates\n", fw, fc, fs, fu
    printf "  ratio EPyMARL/fairgne: wall %.1fx, CPU %.1fx (fairgne env steps/s / EPyMARL %.1fx)\n", ew / fw, ec / fc, fs / es }'
