//! [`Gated`]: a future polled only after its own waker fired. A session task's `select!` is woken
//! about once a tick by its busy branch (the next input, the next pose); without the gate every
//! wake-up polls the quiet branches too (shutdown, takeover, idle and heartbeat timers, the
//! outgoing queue), each touching its own state, for nothing.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::task::{Context, Poll, Wake, Waker};

use futures_util::task::AtomicWaker;

/// `inner`, polled only when it asked to be (its waker fired) or when it last completed (it may
/// be ready again at once, as a channel with more items is).
pub(crate) struct Gated<F> {
    inner: F,
    signal: Arc<Signal>,
    /// The waker handed to `inner`, made once.
    waker: Waker,
    /// The task waker last registered with `signal` (registered again only when it changes, or
    /// after a wake-up, which takes it out).
    registered: Option<Waker>,
}

/// What `inner`'s waker does: note the wake-up, then wake the task polling the gate.
struct Signal {
    fired: AtomicBool,
    task: AtomicWaker,
}

impl Wake for Signal {
    fn wake(self: Arc<Self>) {
        self.wake_by_ref();
    }

    fn wake_by_ref(self: &Arc<Self>) {
        self.fired.store(true, Ordering::Release);
        self.task.wake();
    }
}

impl<F> Gated<F> {
    /// A gate around `inner`; the first poll reaches it.
    pub fn new(inner: F) -> Self {
        let signal = Arc::new(Signal { fired: AtomicBool::new(true), task: AtomicWaker::new() });
        let waker = Waker::from(Arc::clone(&signal));
        Self { inner, signal, waker, registered: None }
    }

    /// The future inside.
    pub fn get_mut(&mut self) -> &mut F {
        &mut self.inner
    }
}

impl<F: Future + Unpin> Future for Gated<F> {
    type Output = F::Output;

    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<F::Output> {
        let this = &mut *self;
        if !this.registered.as_ref().is_some_and(|w| w.will_wake(cx.waker())) {
            this.signal.task.register(cx.waker());
            this.registered = Some(cx.waker().clone());
        }
        // Not fired: no wake-up took the registered waker out since it was registered (each one
        // taken is registered again below), so the common poll touches only the flag.
        if !this.signal.fired.swap(false, Ordering::AcqRel) {
            return Poll::Pending;
        }
        this.signal.task.register(cx.waker());
        let polled = Pin::new(&mut this.inner).poll(&mut Context::from_waker(&this.waker));
        if polled.is_ready() {
            this.signal.fired.store(true, Ordering::Release);
        }
        polled
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;
    use std::time::Duration;

    /// Counts its polls; ready once `open` is set (then it wakes nothing).
    struct Counting {
        polls: Arc<AtomicUsize>,
        open: Arc<AtomicBool>,
        waker: Arc<std::sync::Mutex<Option<Waker>>>,
    }

    impl Future for Counting {
        type Output = ();
        fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<()> {
            self.polls.fetch_add(1, Ordering::SeqCst);
            if self.open.load(Ordering::SeqCst) {
                return Poll::Ready(());
            }
            *self.waker.lock().unwrap() = Some(cx.waker().clone());
            Poll::Pending
        }
    }

    #[tokio::test]
    async fn a_gated_branch_is_polled_only_after_its_own_wake_up() {
        let (polls, open, waker) = (Arc::default(), Arc::new(AtomicBool::new(false)), Arc::default());
        let mut gated =
            Gated::new(Counting { polls: Arc::clone(&polls), open: Arc::clone(&open), waker: Arc::clone(&waker) });
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<u32>();
        for i in 0..50 {
            tx.send(i).unwrap();
        }
        // Fifty wake-ups of the other branch; the gated one is polled once (its first poll).
        for _ in 0..50 {
            tokio::select! {
                biased;
                () = &mut gated => panic!("not ready yet"),
                Some(_) = rx.recv() => {}
            }
        }
        assert_eq!(polls.load(Ordering::SeqCst), 1);
        // Its own wake-up gets it polled, and it completes.
        open.store(true, Ordering::SeqCst);
        waker.lock().unwrap().take().unwrap().wake();
        tokio::time::timeout(Duration::from_secs(5), &mut gated).await.expect("the wake-up reached the gate");
        assert_eq!(polls.load(Ordering::SeqCst), 2);
    }

    #[tokio::test]
    async fn a_channel_behind_a_gate_yields_every_item() {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<u32>(8);
        let mut next = Gated::new(futures_util::future::poll_fn(move |cx| rx.poll_recv(cx)));
        let sender = tokio::spawn(async move {
            for i in 0..100 {
                tx.send(i).await.unwrap();
            }
        });
        let mut got = Vec::new();
        while let Some(i) = (&mut next).await {
            got.push(i);
        }
        sender.await.unwrap();
        assert_eq!(got, (0..100).collect::<Vec<_>>());
    }
}
