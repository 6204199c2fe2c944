//! TensorBoard event files (`RUN/tb/events.out.tfevents.*`) for the in-process run and the
//! learner service alike: the `metrics.jsonl` numbers against env steps, and λ per dual
//! update.
//!
//! The format is TFRecord: each record is `u64 length (LE) · u32 masked CRC32C of those 8
//! bytes · data · u32 masked CRC32C of the data`, the data one `Event` protobuf. The first
//! event names the file version. The three messages we need (`Event`, `Summary`,
//! `Summary.Value`, plus `SessionLog` for a resume) are declared here with prost's derive
//! macros from `tensorflow/core/util/event.proto` and `framework/summary.proto`: no `protoc`,
//! no generated code, and only the fields we write (protobuf readers skip nothing and miss
//! nothing: absent fields are defaults).
//!
//! A resumed run starts a new file beginning with `SessionLog START` at the checkpoint's
//! step: TensorBoard merges the files of a folder, and on that event drops the earlier
//! file's points at or after that step (they are done again after the checkpoint), so a
//! curve shows each step once, from the latest session.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use crate::trainer::EvalMetrics;

/// The run folder's subfolder of event files.
pub const TB_DIR: &str = "tb";

// --- the protobuf messages (field numbers as in TensorFlow's .proto files) ---

#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5, 6")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
    #[prost(message, tag = "6")]
    SessionLog(SessionLog),
}

#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    /// `oneof value { float simple_value = 2; ... }`: a one-member oneof is an optional
    /// field on the wire.
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SessionLog {
    /// `SessionStatus`: 1 = START.
    #[prost(int32, tag = "1")]
    status: i32,
}

const SESSION_START: i32 = 1;

// --- CRC32C (Castagnoli), as TFRecord uses it ---

const fn crc32c_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            // 0x82F63B78: the Castagnoli polynomial 0x1EDC6F41, bit-reversed.
            c = if c & 1 != 0 {
                (c >> 1) ^ 0x82F6_3B78
            } else {
                c >> 1
            };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
}

static CRC32C_TABLE: [u32; 256] = crc32c_table();

/// CRC32C of `data` (a byte at a time: event files are a few hundred bytes per
/// evaluation, so speed does not matter).
pub fn crc32c(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c = CRC32C_TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC: rotate right by 15 and add a constant, so a CRC stored inside
/// CRC'd data does not make the outer CRC degenerate.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let c = crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One event file, appended to record by record.
#[derive(Debug)]
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Creates `run_dir/tb/` and a new event file in it. `resumed_at`: the env step a
    /// resumed run continues from (written as `SessionLog START`, see the module comment).
    pub fn create(run_dir: &Path, resumed_at: Option<u64>) -> io::Result<Self> {
        static SEQ: AtomicU64 = AtomicU64::new(0);
        let dir = run_dir.join(TB_DIR);
        std::fs::create_dir_all(&dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .ok()
            .filter(|h| !h.is_empty() && !h.contains('/'))
            .unwrap_or_else(|| "localhost".to_owned());
        // TensorBoard finds files by the "tfevents" in their name and reads a folder's
        // files in name order: seconds first, so a resumed session's file sorts last.
        let name = format!(
            "events.out.tfevents.{:010}.{host}.{}.{}",
            now() as u64,
            std::process::id(),
            SEQ.fetch_add(1, Ordering::Relaxed)
        );
        let path = dir.join(name);
        let file = File::options().create_new(true).write(true).open(&path)?;
        let mut w = EventWriter {
            out: BufWriter::new(file),
            path,
        };
        w.event(0, What::FileVersion("brain.Event:2".to_owned()))?;
        if let Some(step) = resumed_at {
            w.event(
                step,
                What::SessionLog(SessionLog {
                    status: SESSION_START,
                }),
            )?;
        }
        w.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn event(&mut self, step: u64, what: What) -> io::Result<()> {
        let ev = Event {
            wall_time: now(),
            step: i64::try_from(step).unwrap_or(i64::MAX),
            what: Some(what),
        };
        let data = prost::Message::encode_to_vec(&ev);
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.out.write_all(&data)?;
        self.out.write_all(&masked_crc32c(&data).to_le_bytes())
    }

    /// One event holding every `(tag, value)` at `step` (TensorBoard scalars are f32).
    pub fn scalars<T: AsRef<str>>(&mut self, step: u64, values: &[(T, f64)]) -> io::Result<()> {
        let value = values
            .iter()
            .map(|(tag, v)| SummaryValue {
                tag: tag.as_ref().to_owned(),
                simple_value: Some(*v as f32),
            })
            .collect();
        self.event(step, What::Summary(Summary { value }))
    }

    /// The numbers of one `metrics.jsonl` line, at its env step, then flushed (an
    /// evaluation is seconds apart, and TensorBoard should see it while the run goes on).
    pub fn eval(&mut self, m: &EvalMetrics) -> io::Result<()> {
        self.scalars(m.env_steps, &eval_scalars(m))?;
        self.flush()
    }

    /// λ after one dual update, on the env-step axis every other tag has (`t_env`: the
    /// run's env steps when the learner saw it), with the update's version (the
    /// coordinator's, or the in-process controller's, which plays its part) as a tag of its own.
    pub fn lambda_update(&mut self, t_env: u64, version: u64, lambda: f64) -> io::Result<()> {
        self.scalars(
            t_env,
            &[
                ("coordinator/lambda", lambda),
                ("coordinator/lambda_version", version as f64),
            ],
        )
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

/// Where each `metrics.jsonl` field goes on TensorBoard: the one table a metric needs an
/// entry in (a field of [`EvalMetrics`] is written to `metrics.jsonl` by serde, so this is
/// all TensorBoard needs to know). `env_steps` is the step itself; `eval` (the per-episode
/// columns) stays in the JSON; `workloads` becomes `eval/workload_<agent>`; `ppo.<field>` is
/// `ppo/<field>`. A field missing here fails `every_metric_has_a_tag`.
pub const TAGS: &[(&str, &str)] = &[
    ("success", "eval/success"),
    ("jfi", "eval/jfi"),
    ("constraint_sat", "eval/constraint_sat"),
    ("kkt_sat", "eval/kkt_sat"),
    ("return", "eval/return"),
    ("length", "eval/length"),
    ("lambda", "dual/lambda"),
    ("lambda_now", "dual/lambda_now"),
    ("lambda_version", "dual/lambda_version"),
    ("tau", "dual/tau"),
    ("train_success", "train/success"),
    ("train_jfi", "train/jfi"),
    ("train_return", "train/return"),
    ("train_length", "train/length"),
    ("train_episodes", "train/episodes"),
    ("loss", "train/loss"),
    ("grad_norm", "train/grad_norm"),
    ("epsilon", "train/epsilon"),
    ("updates_skipped", "train/updates_skipped"),
    ("episodes", "progress/episodes"),
    ("updates", "progress/updates"),
    ("env_steps_per_s", "perf/env_steps_per_s"),
    ("updates_per_s", "perf/updates_per_s"),
    ("wall_s", "perf/wall_s"),
];

/// The `metrics.jsonl` fields that are no scalar of their own on TensorBoard.
#[cfg(test)]
const NOT_SCALARS: &[&str] = &["env_steps", "eval", "workloads", "ppo"];

/// Every numeric field of an evaluation's `metrics.jsonl` line as `(field, tag, value)`:
/// the field's name in the JSON (`workload_<agent>`, `ppo_<field>` for the nested ones), its
/// TensorBoard tag by [`TAGS`]. What TensorBoard and the learner's Prometheus gauge both show.
pub fn eval_fields(m: &EvalMetrics) -> Vec<(String, String, f64)> {
    let json = serde_json::to_value(m).expect("an evaluation serialises");
    let mut v = Vec::new();
    for (field, tag) in TAGS {
        if let Some(x) = json.get(*field).and_then(|x| x.as_f64()) {
            v.push((field.to_string(), tag.to_string(), x));
        }
    }
    for (i, w) in m.workloads.iter().enumerate() {
        v.push((format!("workload_{i}"), format!("eval/workload_{i}"), *w));
    }
    if let Some(serde_json::Value::Object(p)) = json.get("ppo") {
        for (k, x) in p {
            if let Some(x) = x.as_f64() {
                v.push((format!("ppo_{k}"), format!("ppo/{k}"), x));
            }
        }
    }
    v
}

/// The TensorBoard scalars of an evaluation ([`eval_fields`]' tags; the per-episode
/// columns of `eval` stay in the JSON).
pub fn eval_scalars(m: &EvalMetrics) -> Vec<(String, f64)> {
    eval_fields(m)
        .into_iter()
        .map(|(_, tag, x)| (tag, x))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_known_vectors() {
        // The check value of CRC-32C, and RFC 3720 (iSCSI) B.4's test patterns.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
        let inc: Vec<u8> = (0..32).collect();
        assert_eq!(crc32c(&inc), 0x46DD_794E);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn mask_is_rotate_and_add() {
        let c = crc32c(b"123456789");
        let m = masked_crc32c(b"123456789");
        // Unmasking (TensorFlow's crc32c::Unmask) gives the CRC back.
        assert_eq!(m.wrapping_sub(0xa282_ead8).rotate_left(15), c);
        // TensorFlow's crc32c::Mask as written there (shifts), against our rotate.
        #[allow(clippy::manual_rotate)]
        let tf = ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8);
        assert_eq!(m, tf);
    }

    /// Reads the records back, checking both CRCs of each.
    fn records(bytes: &[u8]) -> Vec<Event> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(data));
            out.push(<Event as prost::Message>::decode(data).unwrap());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn writes_version_session_start_and_scalars() {
        let dir = std::env::temp_dir().join(format!("fairgne-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut w = EventWriter::create(&dir, Some(300)).unwrap();
        w.scalars(500, &[("eval/jfi", 0.75), ("dual/lambda", 2.5)])
            .unwrap();
        w.lambda_update(1000, 7, 1.25).unwrap();
        w.flush().unwrap();
        let path = w.path().to_path_buf();
        assert!(path.starts_with(dir.join(TB_DIR)));
        let name = path.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let ev = records(&std::fs::read(&path).unwrap());
        assert_eq!(ev.len(), 4);
        assert_eq!(ev[0].what, Some(What::FileVersion("brain.Event:2".into())));
        assert_eq!(ev[1].step, 300);
        assert_eq!(ev[1].what, Some(What::SessionLog(SessionLog { status: 1 })));
        assert_eq!(ev[2].step, 500);
        let Some(What::Summary(s)) = &ev[2].what else {
            panic!("not a summary: {:?}", ev[2]);
        };
        assert_eq!(s.value.len(), 2);
        assert_eq!(s.value[0].tag, "eval/jfi");
        assert_eq!(s.value[0].simple_value, Some(0.75));
        assert_eq!(s.value[1].simple_value, Some(2.5));
        assert_eq!(ev[3].step, 1000);
        let Some(What::Summary(s)) = &ev[3].what else {
            panic!("not a summary: {:?}", ev[3]);
        };
        let tags: Vec<_> = s
            .value
            .iter()
            .map(|v| (v.tag.as_str(), v.simple_value))
            .collect();
        assert_eq!(
            tags,
            [
                ("coordinator/lambda", Some(1.25)),
                ("coordinator/lambda_version", Some(7.0))
            ]
        );
        assert!(ev.iter().all(|e| e.wall_time > 1.0e9));
        // A second writer in the same folder gets its own file.
        let w2 = EventWriter::create(&dir, None).unwrap();
        assert_ne!(w2.path(), path);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn every_metric_is_a_tag_once() {
        let m = EvalMetrics {
            env_steps: 1,
            episodes: 2,
            updates: 3,
            success: 0.5,
            jfi: 0.9,
            lambda: 1.0,
            lambda_now: 1.5,
            lambda_version: 4,
            tau: 0.85,
            constraint_sat: 0.6,
            kkt_sat: 0.7,
            ret: 120.0,
            length: 20.0,
            epsilon: 0.1,
            train_episodes: 5,
            train_success: 0.4,
            train_jfi: 0.8,
            train_return: 100.0,
            train_length: 30.0,
            loss: 0.25,
            grad_norm: 2.0,
            updates_per_s: 10.0,
            env_steps_per_s: 1000.0,
            wall_s: 12.0,
            updates_skipped: 6,
            workloads: [1.0, 2.0, 3.0],
            eval: Default::default(),
            ppo: Some(crate::trainer::PpoMetrics {
                critic_loss: 0.1,
                entropy: 0.2,
                clip_fraction: 0.3,
                approx_kl: 0.4,
                cost_critic_loss: 0.5,
            }),
        };
        // Every field of the metrics.jsonl line has a tag, or is no scalar of its own.
        let json = serde_json::to_value(&m).unwrap();
        for key in json.as_object().unwrap().keys() {
            assert!(
                TAGS.iter().any(|(f, _)| f == key) || NOT_SCALARS.contains(&key.as_str()),
                "metrics.jsonl field `{key}` has no TensorBoard tag in TAGS"
            );
        }
        let s = eval_scalars(&m);
        let mut tags: Vec<&str> = s.iter().map(|t| t.0.as_str()).collect();
        tags.sort_unstable();
        tags.dedup();
        assert_eq!(tags.len(), s.len());
        let get = |t: &str| s.iter().find(|x| x.0 == t).unwrap().1;
        assert_eq!(get("eval/workload_2"), 3.0);
        assert_eq!(get("eval/kkt_sat"), 0.7);
        assert_eq!(get("perf/env_steps_per_s"), 1000.0);
        assert_eq!(get("train/updates_skipped"), 6.0);
        assert_eq!(get("ppo/cost_critic_loss"), 0.5);
        assert_eq!(s.len(), TAGS.len() + 3 + 5);
    }
}
