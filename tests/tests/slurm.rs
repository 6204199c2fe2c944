//! fairgne on a real Slurm: `deploy/slurm/cluster.sh` starts a one-node cluster (munged,
//! slurmctld, slurmd, all state in a temporary folder) and tears it down; the real `fairgne`
//! submits to it with the real `sbatch`, and the test uses the real `squeue` and `scancel`.
//! Where Slurm is not installed and apt cannot install it, the tests say so and skip.
//!
//! - a 4-cell grid through `--slurm`, one array task cancelled mid-run, the grid submitted
//!   again: `runs.csv` equals the same grid run locally; `--status` at every step;
//! - `fairgne train --slurm --nodes 2`: two job steps (both on the one node), remote actors
//!   over mutual TLS, plaintext and wrong certificates refused, scancel and `--resume`.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fairgne_proto::v1::WatchPolicyRequest;
use fairgne_proto::v1::learner_stream_client::LearnerStreamClient;
use fairgne_tests::{ACTOR_BIN, FAIRGNE_BIN, Spawned, TempDir, bin_path, scrape, tiny_config};
use tonic::transport::{Certificate, ClientTlsConfig, Identity};

/// One cluster at a time: each test starts its own on the same host's CPUs.
static CLUSTER: Mutex<()> = Mutex::new(());

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/slurm/cluster.sh")
}

/// A running one-node cluster; stopped and removed on drop.
struct Cluster {
    dir: PathBuf,
}

impl Cluster {
    /// `None` (after saying why) where Slurm cannot be installed.
    fn up(tag: &str) -> Option<Self> {
        let dir = std::env::temp_dir().join(format!("fairgne-slurm-{tag}-{}", std::process::id()));
        let out = Command::new(script()).arg("up").arg(&dir).output().unwrap();
        if out.status.code() == Some(3) {
            // Straight to the terminal: the harness would swallow eprintln! of a passing test.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED: Slurm is not installed and apt cannot install it here: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
            return None;
        }
        assert!(
            out.status.success(),
            "cluster.sh up failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Some(Self { dir })
    }

    fn conf(&self) -> PathBuf {
        self.dir.join("slurm.conf")
    }

    /// A command of the cluster's (squeue, scancel, …) or fairgne, with SLURM_CONF set.
    fn cmd(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf());
        c
    }

    fn fairgne(&self, args: &[&str]) -> Output {
        self.cmd(bin_path(FAIRGNE_BIN).unwrap())
            .args(args)
            .output()
            .unwrap()
    }

    /// Ids (`JOB_INDEX`) and states of the array tasks and jobs squeue lists.
    fn queue(&self) -> Vec<(String, String)> {
        let out = self
            .cmd("squeue")
            .args(["-h", "-r", "-o", "%i %T"])
            .output()
            .unwrap();
        assert!(out.status.success(), "squeue: {out:?}");
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| l.split_once(' '))
            .map(|(i, s)| (i.to_string(), s.to_string()))
            .collect()
    }

    fn wait_job_gone(&self, job: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while self
            .queue()
            .iter()
            .any(|(i, _)| i == job || i.starts_with(&format!("{job}_")))
        {
            assert!(
                Instant::now() < deadline,
                "job {job} still queued: {:?}",
                self.queue()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn scancel(&self, id: &str) {
        let st = self.cmd("scancel").arg(id).status().unwrap();
        assert!(st.success(), "scancel {id}");
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let out = Command::new(script()).arg("down").arg(&self.dir).output();
        let ok = out.as_ref().is_ok_and(|o| o.status.success());
        if !ok {
            eprintln!("cluster.sh down failed: {out:?}");
        }
    }
}

/// After `down`: no daemon of the cluster in `dir` runs, and the folder is gone.
fn assert_torn_down(dir: &Path) {
    assert!(!dir.exists(), "{} is left", dir.display());
    let needle = dir.display().to_string();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        let environ = std::fs::read(entry.path().join("environ")).unwrap_or_default();
        let text = String::from_utf8_lossy(&[cmdline, environ].concat()).into_owned();
        let daemon = ["slurmctld", "slurmd", "slurmstepd", "munged"]
            .iter()
            .any(|d| text.contains(d));
        assert!(
            !(daemon && text.contains(&needle)),
            "a process of the test's cluster is left: {:?}",
            entry.path()
        );
    }
}

fn text(o: &Output) -> String {
    format!(
        "status {}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

const TINY: &str = "qmix = { hidden_dim = 16, mixing_embed_dim = 8, hypernet_embed = 16, \
    batch_size = 4, buffer_size = 64, epsilon_anneal_time = 2000, target_update_interval = 5 }, \
    run = { eval_every = 500, eval_episodes = 4, checkpoint_every = 500 }";

fn write_grid(dir: &Path) -> PathBuf {
    let grid = dir.join("slurm-smoke.toml");
    let text = format!(
        "seeds = [1, 2]\nt_max = 4000\n\
         [[row]]\nname = \"gini-10\"\nconfig = \"gini-10\"\nset = {{ {TINY} }}\n\
         [[row]]\nname = \"fair-gne\"\nconfig = \"fair-gne-tau-0.85\"\n\
         set = {{ {TINY}, dual = {{ update_every = 2, eta = 0.05 }} }}\n"
    );
    std::fs::write(&grid, text).unwrap();
    grid
}

/// `--status`: each cell's (state, rest of its line).
fn status(c: &Cluster, grid: &Path, out: &Path) -> Vec<(String, String, String)> {
    let o = c.fairgne(&[
        "experiment",
        grid.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--status",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let s = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(!s.contains("squeue did not answer"), "{s}");
    s.lines()
        .skip(2)
        .map(|l| {
            let mut f = l.split_whitespace();
            let cell = f.next().unwrap_or_default().to_string();
            let state = f.next().unwrap_or_default().to_string();
            (cell, state, f.collect::<Vec<_>>().join(" "))
        })
        .collect()
}

fn states(st: &[(String, String, String)]) -> Vec<&str> {
    st.iter().map(|(_, s, _)| s.as_str()).collect()
}

fn submit(c: &Cluster, grid: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "experiment",
        grid.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--slurm",
        "--jobs",
        "2",
    ];
    args.extend(extra);
    c.fairgne(&args)
}

/// runs.csv without its wall-clock column (the one figure two runs never share).
fn runs_csv(c: &Cluster, out: &Path) -> String {
    let o = c.fairgne(&["report", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let wall = header.iter().position(|h| *h == "wall_s").unwrap();
    csv.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            [&f[..wall], &f[wall + 1..]].concat().join(",")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The cell that runs now with a checkpoint behind it and its array task, if any.
fn running_with_checkpoint(
    st: &[(String, String, String)],
    out: &Path,
) -> Option<(String, String)> {
    st.iter().find_map(|(cell, state, rest)| {
        let dir = out.join(cell);
        let task = rest.split_whitespace().last()?.to_string();
        (state == "running" && dir.join("checkpoint.bin").exists() && !dir.join("DONE").exists())
            .then(|| (cell.clone(), task))
    })
}

/// Waits for a cell of array job `job` that runs with a checkpoint behind it, cancels its
/// task, and checks `--status` calls it failed with the run's last log line; the cell.
fn cancel_a_running_cell(c: &Cluster, grid: &Path, out: &Path, job: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(300);
    let (cell, task) = loop {
        let st = status(c, grid, out);
        assert!(!states(&st).contains(&"failed"), "{st:?}");
        if let Some(found) = running_with_checkpoint(&st, out) {
            break found;
        }
        assert!(Instant::now() < deadline, "no cell ran: {st:?}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(task.starts_with(&format!("{job}_")), "{task}");
    c.scancel(&task);
    c.wait_job_gone(&task, Duration::from_secs(60));
    let st = status(c, grid, out);
    let mine = st.iter().find(|(n, _, _)| *n == cell).unwrap();
    assert_eq!(mine.1, "failed", "{st:?}");
    assert!(mine.2.contains("SIGTERM"), "the last log line: {st:?}");
    cell
}

#[test]
fn a_grid_on_slurm_survives_a_cancelled_task_and_equals_the_local_grid() {
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    // Declared first, dropped last: the cluster (and its jobs) go before their folders.
    let tmp = TempDir::new("slurm-grid").unwrap();
    let Some(c) = Cluster::up("grid") else { return };
    let cluster_dir = c.dir.clone();
    let grid = write_grid(tmp.path());
    let out = tmp.path().join("on-slurm");

    // Bad input: an unknown partition is refused with sbatch's own words.
    let o = submit(&c, &grid, &out, &["--partition", "no-such-partition"]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("invalid partition"), "{}", text(&o));
    assert_eq!(states(&status(&c, &grid, &out)), ["pending"; 4]);

    let o = submit(&c, &grid, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let job = String::from_utf8_lossy(&o.stdout).trim().to_string();
    let script = std::fs::read_to_string(out.join("slurm/grid.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-3%2"), "{script}");
    assert!(script.contains("#SBATCH --signal=TERM@"), "{script}");
    // A grid already queued is not submitted twice.
    let o = submit(&c, &grid, &out, &[]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains(&format!("already queued or running as Slurm job {job}")));

    let cell = cancel_a_running_cell(&c, &grid, &out, &job);

    // The rest of the array finishes; submitted again, only the cancelled cell runs.
    c.wait_job_gone(&job, Duration::from_secs(600));
    let st = status(&c, &grid, &out);
    assert_eq!(
        states(&st).iter().filter(|s| **s == "done").count(),
        3,
        "{st:?}"
    );
    let o = submit(&c, &grid, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let again = String::from_utf8_lossy(&o.stdout).trim().to_string();
    let script = std::fs::read_to_string(out.join("slurm/grid.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-0%2"), "{script}");
    assert!(script.contains(&format!("  {cell}\n")), "{script}");
    c.wait_job_gone(&again, Duration::from_secs(300));
    assert_eq!(states(&status(&c, &grid, &out)), ["done"; 4]);
    let o = submit(&c, &grid, &out, &[]);
    assert!(
        o.status.success() && text(&o).contains("nothing to submit"),
        "{}",
        text(&o)
    );

    // The same grid run locally gives the same runs.csv.
    let local = tmp.path().join("local");
    let o = c.fairgne(&[
        "experiment",
        grid.to_str().unwrap(),
        "--out",
        local.to_str().unwrap(),
        "--jobs",
        "2",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (on_slurm, here) = (runs_csv(&c, &out), runs_csv(&c, &local));
    assert_eq!(
        on_slurm.lines().count(),
        5,
        "a header and 4 cells: {on_slurm}"
    );
    assert_eq!(on_slurm, here);
    drop(c);
    assert_torn_down(&cluster_dir);
}

#[test]
fn without_sbatch_on_path_slurm_says_what_is_missing() {
    let o = Command::new(bin_path(FAIRGNE_BIN).unwrap())
        .env("PATH", "/nonexistent")
        .args([
            "train",
            "--slurm",
            "--nodes",
            "2",
            "--run-dir",
            "/tmp/never",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("`sbatch`") && e.contains("PATH"), "{e}");
    let tmp = TempDir::new("slurm-nopath").unwrap();
    let grid = write_grid(tmp.path());
    let o = Command::new(bin_path(FAIRGNE_BIN).unwrap())
        .env("PATH", "/nonexistent")
        .arg("experiment")
        .arg(&grid)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .arg("--slurm")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("`sbatch`") && e.contains("PATH"), "{e}");
    assert!(!tmp.path().join("out").exists(), "nothing is written");
}

/// `WatchPolicy` at `addr` with `tls` (None: plaintext): whether weights came.
fn watch_ok(addr: &str, tls: Option<ClientTlsConfig>, token: &str) -> bool {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let Some(ch) = fairgne_tests::grpc_channel(addr, tls).await else {
            return false;
        };
        let mut req = tonic::Request::new(WatchPolicyRequest {});
        req.metadata_mut()
            .insert("authorization", format!("Bearer {token}").parse().unwrap());
        match LearnerStreamClient::new(ch).watch_policy(req).await {
            Ok(s) => matches!(s.into_inner().message().await, Ok(Some(_))),
            Err(_) => false,
        }
    })
}

/// A client identity from a CA the run never saw.
fn stranger() -> (String, String) {
    use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca_key = KeyPair::generate().unwrap();
    let issuer = Issuer::new(ca, ca_key);
    let p = CertificateParams::new(vec!["rogue".to_string()]).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = p.signed_by(&key, &issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}

/// The real actor binary, in plaintext and with a stranger's certificate, streams nothing:
/// the learner still counts the one remote actor of the job.
fn refuse_real_actors(run: &Path, learner: &str, maddr: std::net::SocketAddr) {
    let (cert, key) = stranger();
    let (cert_file, key_file) = (run.join("stranger.pem"), run.join("stranger.key"));
    std::fs::write(&cert_file, cert).unwrap();
    std::fs::write(&key_file, key).unwrap();
    let s = |p: &Path| p.display().to_string();
    let base = |id: u32, extra: &[String]| {
        let mut a = vec![
            "--config".to_string(),
            s(&run.join("config.toml")),
            "--actor-id".into(),
            id.to_string(),
            "--transport".into(),
            "grpc".into(),
            "--learner".into(),
            learner.to_string(),
            "--auth-token-file".into(),
            s(&run.join("tls/token")),
        ];
        a.extend_from_slice(extra);
        a
    };
    let rogue = [
        "--tls-ca".to_string(),
        s(&run.join("tls/ca.pem")),
        "--tls-cert".into(),
        s(&cert_file),
        "--tls-key".into(),
        s(&key_file),
    ];
    let mut bad = [
        Spawned::spawn(ACTOR_BIN, &base(7001, &[])).unwrap(),
        Spawned::spawn(ACTOR_BIN, &base(7002, &rogue)).unwrap(),
    ];
    std::thread::sleep(Duration::from_secs(3));
    let m = scrape(maddr).unwrap();
    assert_eq!(m.get("actors{transport=\"grpc\"}"), Some(&1.0), "{m:?}");
    for a in &mut bad {
        a.kill9().unwrap();
    }
}

fn train_slurm(c: &Cluster, run: &Path, config: &Path, resume: bool) -> String {
    let mut args = vec![
        "train",
        "--slurm",
        "--nodes",
        "2",
        "--actors",
        "1",
        "--actors-per-node",
        "1",
        "--run-dir",
        run.to_str().unwrap(),
        // One node here: both steps' tasks on it.
        "--sbatch-arg=--nodes=1",
        "--sbatch-arg=--ntasks-per-node=2",
    ];
    if resume {
        args.push("--resume");
    } else {
        args.extend(["--config", config.to_str().unwrap()]);
    }
    let o = c.fairgne(&args);
    assert!(o.status.success(), "{}", text(&o));
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn last_env_steps(run: &Path) -> u64 {
    fairgne_tests::read_jsonl(&run.join("metrics.jsonl"))
        .last()
        .and_then(|m| m["env_steps"].as_u64())
        .unwrap_or(0)
}

#[test]
fn one_run_on_two_nodes_trains_over_mutual_tls_stops_on_scancel_and_resumes() {
    let _one = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = TempDir::new("slurm-train").unwrap();
    let Some(c) = Cluster::up("train") else {
        return;
    };
    let cluster_dir = c.dir.clone();
    let config = tmp.path().join("tiny.toml");
    std::fs::write(&config, tiny_config(0.85, 12_000, 1)).unwrap();
    let run = tmp.path().join("run");
    let job = train_slurm(&c, &run, &config, false);

    let remote: serde_json::Value = wait_for("remote.json", Duration::from_secs(120), || {
        let t = std::fs::read_to_string(run.join("remote.json")).ok()?;
        serde_json::from_str(&t).ok()
    });
    assert_eq!(remote["job"], job.as_str());
    let o = c.fairgne(&[
        "train",
        "--slurm",
        "--resume",
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains(&format!("already queued or running as Slurm job {job}")));
    let learner = remote["learner"].as_str().unwrap().to_string();
    let steps = c
        .cmd("squeue")
        .args(["-h", "-s", "-j", &job, "-o", "%i %N"])
        .output()
        .unwrap();
    let steps = String::from_utf8_lossy(&steps.stdout).into_owned();
    assert!(steps.contains(&format!("{job}.0 ")), "{steps}");
    assert!(steps.contains(&format!("{job}.1 ")), "{steps}");

    // The run's CA, client certificate and token get the weights; plaintext, a stranger's
    // certificate or none at all do not.
    let tls = |p: &str| std::fs::read_to_string(run.join("tls").join(p)).unwrap();
    let token = tls("token").trim().to_string();
    let trusted = || ClientTlsConfig::new().ca_certificate(Certificate::from_pem(tls("ca.pem")));
    let me = Identity::from_pem(tls("client.pem"), tls("client.key"));
    assert!(watch_ok(&learner, Some(trusted().identity(me)), &token));
    assert!(!watch_ok(&learner, None, &token), "plaintext was served");
    let (cert, key) = stranger();
    let rogue = trusted().identity(Identity::from_pem(cert, key));
    assert!(
        !watch_ok(&learner, Some(rogue), &token),
        "a stranger's certificate"
    );
    assert!(
        !watch_ok(&learner, Some(trusted()), &token),
        "no client certificate"
    );

    // The remote actor's steps arrive over gRPC; then scancel stops the run cleanly.
    let maddr: std::net::SocketAddr = std::fs::read_to_string(run.join("learner.metrics-addr"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    wait_for("steps over gRPC", Duration::from_secs(120), || {
        let m = scrape(maddr).ok()?;
        let grpc = m
            .get("env_steps_received_total{transport=\"grpc\"}")
            .copied()?;
        (grpc > 0.0 && last_env_steps(&run) >= 1000).then_some(())
    });
    refuse_real_actors(&run, &learner, maddr);
    c.scancel(&job);
    c.wait_job_gone(&job, Duration::from_secs(90));
    let out = std::fs::read_to_string(run.join(format!("slurm/{job}.out"))).unwrap();
    assert!(out.contains("fairgne: stopped; submit it again"), "{out}");
    assert!(run.join("checkpoint.bin").exists());
    let stopped_at = last_env_steps(&run);
    assert!(stopped_at < 12_000, "{stopped_at}");

    // --resume: a new job, new certificates, to t_max.
    let job2 = train_slurm(&c, &run, &config, true);
    c.wait_job_gone(&job2, Duration::from_secs(600));
    let out = std::fs::read_to_string(run.join(format!("slurm/{job2}.out"))).unwrap();
    assert!(out.contains("fairgne: finished"), "{out}");
    // At t_max the remote actors stop on their own, not killed by the script.
    assert!(
        out.contains("the run ended: stopping the remote actors"),
        "{out}"
    );
    assert!(!out.contains("Killed"), "{out}");
    assert!(last_env_steps(&run) >= 12_000, "{}", last_env_steps(&run));
    drop(c);
    assert_torn_down(&cluster_dir);
}
