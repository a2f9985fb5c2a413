//! The CPU worker pool: a fixed set of threads behind a bounded queue.
//!
//! Async handlers never run numerical work themselves; they hand a closure to [`WorkerPool::run`]
//! and await its result. A full queue is refused at once (the caller answers 503), and every
//! job carries a [`CancelFlag`] that is set when the awaiting future is dropped (the client went
//! away), when the deadline passes, or when someone cancels the job, so that a worker is freed
//! within one cancellation check even though a timeout alone cannot stop CPU work.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::thread::JoinHandle;

use crossbeam_channel::{Receiver, Sender, TrySendError};
use tokio::sync::oneshot;
use tokio::time::Instant;

use super::error::AppError;
use super::state_clock::StateClock;
use crate::cancel::CancelFlag;

type Task = Box<dyn FnOnce() + Send + 'static>;

/// Fixed worker threads, each running one job at a time inside its own rayon pool of
/// `threads_per_worker` threads (so nested parallelism never oversubscribes the cores).
pub struct WorkerPool {
    tx: Option<Sender<Task>>,
    busy: Arc<AtomicUsize>,
    workers: usize,
    handles: Vec<JoinHandle<()>>,
}

/// Sets the flag when dropped, so a dropped request future cancels its job.
pub struct CancelOnDrop(pub CancelFlag);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

impl WorkerPool {
    /// Starts `workers` threads with a queue of `queue_size` waiting jobs.
    pub fn new(workers: usize, threads_per_worker: usize, queue_size: usize) -> Self {
        let workers = workers.max(1);
        let (tx, rx) = crossbeam_channel::bounded::<Task>(queue_size);
        let busy = Arc::new(AtomicUsize::new(0));
        let handles = (0..workers)
            .map(|i| {
                let rx: Receiver<Task> = rx.clone();
                let busy = busy.clone();
                std::thread::Builder::new()
                    .name(format!("pdcmatch-worker-{i}"))
                    .spawn(move || worker_loop(i, rx, busy, threads_per_worker.max(1)))
                    .expect("spawn worker thread")
            })
            .collect();
        Self {
            tx: Some(tx),
            busy,
            workers,
            handles,
        }
    }

    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Jobs waiting for a worker.
    pub fn queued(&self) -> usize {
        self.tx.as_ref().map_or(0, |t| t.len())
    }

    /// Workers running a job now.
    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::Relaxed)
    }

    /// True when nothing is queued or running.
    pub fn is_idle(&self) -> bool {
        self.queued() == 0 && self.busy() == 0
    }

    fn submit(&self, task: Task) -> Result<(), AppError> {
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| AppError::overloaded("worker pool is shut down"))?;
        match tx.try_send(task) {
            Ok(()) => {
                metrics::gauge!("pdcmatch_queue_depth").set(tx.len() as f64);
                Ok(())
            }
            Err(TrySendError::Full(_)) => {
                metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "queue_full")
                    .increment(1);
                Err(AppError::overloaded(
                    "all workers are busy and the queue is full; retry later",
                ))
            }
            Err(TrySendError::Disconnected(_)) => {
                Err(AppError::overloaded("worker pool is shut down"))
            }
        }
    }

    /// Runs `work` on a worker and awaits its result until `deadline` (see [`Self::start`]).
    pub async fn run<T, F>(
        &self,
        cancel: CancelFlag,
        deadline: Instant,
        work: F,
    ) -> Result<T, AppError>
    where
        T: Send + 'static,
        F: FnOnce(&CancelFlag) -> Result<T, AppError> + Send + 'static,
    {
        self.start(cancel, deadline, work)?.await
    }

    /// Queues `work` now (a full queue is an `overloaded` error at once) and returns a future
    /// of its result, independent of the pool's lifetime so it can be spawned.
    ///
    /// `cancel` is passed to `work` and set when the deadline passes or the returned future is
    /// dropped; a job whose flag is already set when a worker picks it up is skipped.
    pub fn start<T, F>(
        &self,
        cancel: CancelFlag,
        deadline: Instant,
        work: F,
    ) -> Result<impl Future<Output = Result<T, AppError>> + Send + 'static, AppError>
    where
        T: Send + 'static,
        F: FnOnce(&CancelFlag) -> Result<T, AppError> + Send + 'static,
    {
        let (tx, rx) = oneshot::channel();
        let flag = cancel.clone();
        // Backend calls the work makes (shared-cache lookups) are charged to the submitter.
        let clock = StateClock::current();
        self.submit(Box::new(move || {
            let out = if flag.is_cancelled() {
                Err(AppError::cancelled(
                    "cancelled before a worker picked it up",
                ))
            } else {
                match clock {
                    Some(c) => c.enter(|| work(&flag)),
                    None => work(&flag),
                }
            };
            // The receiver is gone when the request was dropped; nothing to report then.
            let _ = tx.send(out);
        }))?;
        let guard = CancelOnDrop(cancel);
        Ok(async move {
            let out = match tokio::time::timeout_at(deadline, rx).await {
                Ok(Ok(out)) => out,
                Ok(Err(_)) => Err(AppError::internal("worker failed while running the job")),
                Err(_) => {
                    metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "deadline")
                        .increment(1);
                    Err(AppError::deadline_exceeded(
                        "the request deadline passed; its work was cancelled",
                    ))
                }
            };
            // Setting the flag after completion is harmless; on the error paths it stops the
            // work at its next check.
            drop(guard);
            out
        })
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        // Closing the channel ends each worker after its current job; do not join, so that a
        // long job cannot block whoever dropped the last reference.
        self.tx.take();
        self.handles.clear();
    }
}

fn worker_loop(index: usize, rx: Receiver<Task>, busy: Arc<AtomicUsize>, threads: usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |t| format!("pdcmatch-worker-{index}-{t}"))
        .build();
    let pool = match pool {
        Ok(p) => Some(p),
        Err(e) => {
            tracing::warn!(error = %e, "worker {index}: no rayon pool; running sequentially");
            None
        }
    };
    for task in rx.iter() {
        let n = busy.fetch_add(1, Ordering::Relaxed) + 1;
        metrics::gauge!("pdcmatch_busy_workers").set(n as f64);
        metrics::gauge!("pdcmatch_queue_depth").set(rx.len() as f64);
        // A panicking job must not take its worker down: the awaiting side sees the dropped
        // sender and answers 500.
        let run = AssertUnwindSafe(task);
        let result = match &pool {
            Some(p) => p.install(|| std::panic::catch_unwind(run)),
            None => std::panic::catch_unwind(run),
        };
        if result.is_err() {
            tracing::error!(worker = index, "job panicked");
        }
        let n = busy.fetch_sub(1, Ordering::Relaxed) - 1;
        metrics::gauge!("pdcmatch_busy_workers").set(n as f64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn full_queue_is_refused_and_deadline_cancels() {
        let pool = Arc::new(WorkerPool::new(1, 1, 1));
        let far = Instant::now() + Duration::from_secs(30);
        let slow = |c: &CancelFlag| {
            while !c.is_cancelled() {
                std::thread::sleep(Duration::from_millis(2));
            }
            Err::<i32, _>(AppError::cancelled("stopped"))
        };
        // One running (cancelled by its short deadline), one queued, the third refused.
        let p = pool.clone();
        let short = Instant::now() + Duration::from_millis(200);
        let a = tokio::spawn(async move { p.run(CancelFlag::new(), short, slow).await });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let p = pool.clone();
        let b = tokio::spawn(async move { p.run(CancelFlag::new(), far, |_| Ok(7)).await });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let c = pool.run(CancelFlag::new(), far, |_| Ok(1)).await;
        assert_eq!(c.unwrap_err().code, "overloaded");
        assert_eq!(a.await.unwrap().unwrap_err().code, "deadline_exceeded");
        assert_eq!(b.await.unwrap().unwrap(), 7);
    }
}
