//! One shutdown signal for a whole process: every thread, blocking loop and async task of
//! every fairgne binary observes the same [`Shutdown`] (in the spirit of mini-redis's
//! `Shutdown` and tokio-util's `CancellationToken`, without tying the library crates to
//! tokio).
//!
//! - A blocking loop asks [`Shutdown::is_requested`] between steps, or sleeps with
//!   [`Shutdown::sleep`], which returns at once when shutdown is requested (no polling).
//! - An async task awaits [`Shutdown::requested`] (a plain future: any executor).
//! - [`Shutdown::install_signal_handlers`] turns SIGINT/SIGTERM into a request. What a second
//!   signal means is the binary's choice ([`SecondSignal`]): exit at once (services and the
//!   in-process trainer: "the user insists"), or only count it (the launcher, which forwards
//!   it to its children and decides itself).
//!
//! A binary that also uses iceoryx2 installs through
//! `fairgne_transport::shm::install_shutdown`, which lets iceoryx2 claim the signals first (see
//! `shm`'s module docs): handlers registered after it chain to it, so both see every signal.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::task::{Context, Poll, Waker};
use std::time::{Duration, Instant};

/// A cloneable handle; all clones see the same request.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<Inner>);

#[derive(Debug, Default)]
struct Inner {
    requested: AtomicBool,
    /// The first signal that asked (0: the program itself asked, or nobody yet).
    signal: AtomicI32,
    signals: AtomicU32,
    /// The wakers of pending [`Requested`] futures, by the future's id (one entry per
    /// future, removed when it is dropped: a finished task leaves nothing behind).
    wakers: Mutex<Wakers>,
    sleepers: Condvar,
}

/// What a second SIGINT/SIGTERM does once the first has requested shutdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SecondSignal {
    /// Exit the process now with status 128 + signal, skipping whatever shutdown was doing.
    ExitNow,
    /// Count it ([`Shutdown::signals`]); the program decides.
    Count,
}

impl Shutdown {
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every observer to stop (idempotent).
    pub fn request(&self) {
        let inner = &*self.0;
        if inner.requested.swap(true, Ordering::SeqCst) {
            return;
        }
        // Under the lock: a sleeper or poller that checked the flag before the swap is
        // already waiting (or registered) and is woken here.
        let wakers = std::mem::take(&mut self.lock().pending);
        inner.sleepers.notify_all();
        for (_, w) in wakers {
            w.wake();
        }
    }

    pub fn is_requested(&self) -> bool {
        self.0.requested.load(Ordering::SeqCst)
    }

    /// The signal that requested shutdown, if one did.
    pub fn signal(&self) -> Option<i32> {
        match self.0.signal.load(Ordering::SeqCst) {
            0 => None,
            s => Some(s),
        }
    }

    /// How many SIGINT/SIGTERM arrived since the handlers were installed.
    pub fn signals(&self) -> u32 {
        self.0.signals.load(Ordering::SeqCst)
    }

    /// The conventional exit status of a process stopped by the signal: 128 + its number.
    pub fn signal_exit_code(&self) -> Option<u8> {
        self.signal().map(|s| (128 + s).clamp(0, 255) as u8)
    }

    /// Sleeps for `d` or until shutdown is requested; returns whether it was.
    pub fn sleep(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        let mut guard = self.lock();
        loop {
            if self.is_requested() {
                return true;
            }
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            guard = self
                .0
                .sleepers
                .wait_timeout(guard, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// A future that completes once shutdown is requested.
    pub fn requested(&self) -> Requested {
        Requested {
            shutdown: self.clone(),
            id: None,
        }
    }

    /// SIGINT and SIGTERM request shutdown (the first one) and then do what `second` says.
    /// Logs each signal. Call it once per process, early (a signal before it kills the
    /// process, as the default disposition does).
    pub fn install_signal_handlers(&self, second: SecondSignal) -> std::io::Result<()> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
        let me = self.clone();
        std::thread::Builder::new()
            .name("signals".to_string())
            .spawn(move || {
                for sig in signals.forever() {
                    let n = me.0.signals.fetch_add(1, Ordering::SeqCst) + 1;
                    let name = signal_name(sig);
                    if n == 1 {
                        let _ = me.0.signal.compare_exchange(
                            0,
                            sig,
                            Ordering::SeqCst,
                            Ordering::SeqCst,
                        );
                        tracing::info!(signal = name, "shutdown requested");
                        me.request();
                    } else if second == SecondSignal::ExitNow {
                        tracing::warn!(signal = name, "second signal: exiting now");
                        std::process::exit(128 + sig);
                    } else {
                        tracing::info!(signal = name, count = n, "signal");
                    }
                }
            })?;
        Ok(())
    }

    fn lock(&self) -> MutexGuard<'_, Wakers> {
        self.0.wakers.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// `SIGINT` / `SIGTERM` / the number.
pub fn signal_name(sig: i32) -> String {
    match sig {
        signal_hook::consts::SIGINT => "SIGINT".to_string(),
        signal_hook::consts::SIGTERM => "SIGTERM".to_string(),
        n => format!("signal {n}"),
    }
}

#[derive(Debug, Default)]
struct Wakers {
    next_id: u64,
    pending: Vec<(u64, Waker)>,
}

/// See [`Shutdown::requested`].
#[derive(Debug)]
pub struct Requested {
    shutdown: Shutdown,
    /// Its slot in the waker list, once polled.
    id: Option<u64>,
}

impl Future for Requested {
    type Output = ();

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<()> {
        if self.shutdown.is_requested() {
            return Poll::Ready(());
        }
        let shutdown = self.shutdown.clone();
        let mut w = shutdown.lock();
        // Checked again under the lock `request` takes before waking: no lost wake-up.
        if shutdown.is_requested() {
            return Poll::Ready(());
        }
        let slot = self
            .id
            .and_then(|id| w.pending.iter_mut().find(|(i, _)| *i == id));
        match slot {
            Some((_, waker)) => waker.clone_from(cx.waker()),
            None => {
                let id = w.next_id;
                w.next_id += 1;
                w.pending.push((id, cx.waker().clone()));
                self.id = Some(id);
            }
        }
        Poll::Pending
    }
}

impl Drop for Requested {
    fn drop(&mut self) {
        if let Some(id) = self.id {
            self.shutdown.lock().pending.retain(|(i, _)| *i != id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_wakes_a_sleeper_at_once_and_every_clone_sees_it() {
        let s = Shutdown::new();
        assert!(!s.sleep(Duration::from_millis(1)), "nobody asked yet");
        let t = s.clone();
        let started = Instant::now();
        let sleeper = std::thread::spawn(move || t.sleep(Duration::from_secs(600)));
        std::thread::sleep(Duration::from_millis(20));
        s.request();
        assert!(sleeper.join().unwrap(), "the sleeper saw the request");
        assert!(started.elapsed() < Duration::from_secs(600));
        assert!(s.clone().is_requested());
        assert_eq!(s.signal(), None, "the program asked, not a signal");
        assert_eq!(s.signal_exit_code(), None);
    }

    #[test]
    fn the_future_completes_on_request_and_at_once_after_it() {
        use std::task::Wake;
        struct Flag(AtomicBool);
        impl Wake for Flag {
            fn wake(self: Arc<Self>) {
                self.0.store(true, Ordering::SeqCst);
            }
        }
        let flag = Arc::new(Flag(AtomicBool::new(false)));
        let waker = Waker::from(flag.clone());
        let mut cx = Context::from_waker(&waker);
        let s = Shutdown::new();
        let mut fut = s.requested();
        assert_eq!(Pin::new(&mut fut).poll(&mut cx), Poll::Pending);
        // Polled again: registered once; a dropped future leaves no waker behind.
        assert_eq!(Pin::new(&mut fut).poll(&mut cx), Poll::Pending);
        assert_eq!(s.lock().pending.len(), 1);
        let mut other = s.requested();
        assert_eq!(Pin::new(&mut other).poll(&mut cx), Poll::Pending);
        assert_eq!(s.lock().pending.len(), 2);
        drop(other);
        assert_eq!(s.lock().pending.len(), 1);
        s.request();
        assert!(flag.0.load(Ordering::SeqCst), "the task was woken");
        assert_eq!(Pin::new(&mut fut).poll(&mut cx), Poll::Ready(()));
        assert_eq!(Pin::new(&mut s.requested()).poll(&mut cx), Poll::Ready(()));
    }
}
