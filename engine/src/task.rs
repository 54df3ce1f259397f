//! Transforms and sinks run as tasks on a small pool of worker threads, one
//! per core by default. A task runs when a message, a raised watermark or a
//! timer concerns it; handing a message to the next node costs a queue push
//! and a schedule, not a thread wake-up, so hops stay in the microseconds on
//! a two-core machine. Sources keep threads of their own: they block on
//! devices, files and pacing.

use std::cell::RefCell;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};

use crate::queue::Wake;

/// Messages a task handles before it yields its worker to others.
pub(crate) const BUDGET: usize = 64;

const IDLE: u8 = 0;
const SCHEDULED: u8 = 1;
const RUNNING: u8 = 2;
/// Running, and woken meanwhile: run again when this run ends.
const NOTIFIED: u8 = 3;
const DONE: u8 = 4;

thread_local! {
    /// On a worker thread: tasks woken by the task it runs, run next by the
    /// same worker. A chain of nodes thus hands messages along without waking
    /// another thread; surplus work is shared through the pool's queue.
    static LOCAL: RefCell<Option<VecDeque<usize>>> = const { RefCell::new(None) };
}

/// How a task's run ended.
pub(crate) enum RunResult {
    /// Nothing to do until woken (by a push, a pop, a watermark or a timer).
    Waiting,
    /// Used up its budget with work left.
    Busy,
    /// Every input ended (or it failed); never runs again.
    Finished,
}

/// Work a task does when run.
pub(crate) trait TaskBody: Send {
    /// Runs for at most [`BUDGET`] messages.
    fn run(&mut self, timers: &Timers, task: usize) -> RunResult;
}

/// One schedulable node.
pub(crate) struct Task {
    id: usize,
    state: AtomicU8,
    run_queue: Sender<Option<usize>>,
    body: Mutex<Option<Box<dyn TaskBody>>>,
}

impl Wake for Task {
    fn wake(&self) {
        loop {
            match self.state.load(Ordering::SeqCst) {
                IDLE => {
                    if self.state.compare_exchange(IDLE, SCHEDULED, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
                        let queued_locally =
                            LOCAL.with_borrow_mut(|local| local.as_mut().map(|l| l.push_back(self.id)).is_some());
                        if !queued_locally {
                            // Each task is queued at most once, so the bounded queue has room.
                            let _ = self.run_queue.send(Some(self.id));
                        }
                        return;
                    }
                }
                RUNNING => {
                    if self.state.compare_exchange(RUNNING, NOTIFIED, Ordering::SeqCst, Ordering::SeqCst).is_ok() {
                        return;
                    }
                }
                _ => return,
            }
        }
    }
}

/// Lateness deadlines of merges waiting on silent inputs.
#[derive(Default)]
pub(crate) struct Timers(Mutex<BinaryHeap<Reverse<(Instant, usize)>>>);

impl Timers {
    /// Wakes `task` at `deadline`.
    pub(crate) fn add(&self, deadline: Instant, task: usize) {
        self.lock().push(Reverse((deadline, task)));
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BinaryHeap<Reverse<(Instant, usize)>>> {
        self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Tasks whose deadline has passed, and how long until the next one.
    fn due(&self) -> (Vec<usize>, Option<Duration>) {
        let mut heap = self.lock();
        let now = Instant::now();
        let mut due = Vec::new();
        while let Some(Reverse((deadline, task))) = heap.peek().copied() {
            if deadline > now {
                return (due, Some(deadline - now));
            }
            heap.pop();
            due.push(task);
        }
        (due, None)
    }
}

/// The tasks of one run and the workers that run them.
pub(crate) struct Pool {
    tasks: Vec<Arc<Task>>,
    run_queue: Sender<Option<usize>>,
    receiver: Receiver<Option<usize>>,
    timers: Arc<Timers>,
    remaining: Mutex<usize>,
}

impl Pool {
    /// A pool for `count` tasks, whose bodies are set with [`Pool::set_body`].
    pub(crate) fn new(count: usize, workers: usize) -> Arc<Self> {
        // Room for every task once, plus one stop signal per worker.
        let (run_queue, receiver) = crossbeam_channel::bounded(count + workers);
        let tasks = (0..count)
            .map(|id| {
                Arc::new(Task { id, state: AtomicU8::new(IDLE), run_queue: run_queue.clone(), body: Mutex::new(None) })
            })
            .collect();
        Arc::new(Self { tasks, run_queue, receiver, timers: Arc::default(), remaining: Mutex::new(count) })
    }

    /// Task `id`, as something edges wake.
    pub(crate) fn waker(&self, id: usize) -> Arc<dyn Wake> {
        self.tasks[id].clone()
    }

    /// Gives task `id` its work and schedules its first run.
    pub(crate) fn set_body(&self, id: usize, body: Box<dyn TaskBody>) {
        *self.tasks[id].body.lock().unwrap_or_else(|p| p.into_inner()) = Some(body);
        self.tasks[id].wake();
    }

    /// Starts `workers` threads; they end once every task has finished. If
    /// the system refuses a thread, the pool runs on those it got (at least one).
    pub(crate) fn spawn_workers(self: &Arc<Self>, workers: usize) -> std::io::Result<Vec<std::thread::JoinHandle<()>>> {
        if self.tasks.is_empty() {
            return Ok(Vec::new());
        }
        let mut threads = Vec::new();
        for i in 0..workers {
            let pool = self.clone();
            match std::thread::Builder::new().name(format!("flow:worker{i}")).spawn(move || pool.work(workers)) {
                Ok(thread) => threads.push(thread),
                Err(err) if threads.is_empty() => return Err(err),
                Err(err) => {
                    tracing::warn!(%err, started = threads.len(), asked = workers, "could not start every worker");
                    break;
                }
            }
        }
        Ok(threads)
    }

    fn work(&self, workers: usize) {
        LOCAL.set(Some(VecDeque::new()));
        loop {
            let (due, wait) = self.timers.due();
            for task in due {
                self.tasks[task].wake();
            }
            let id = match LOCAL.with_borrow_mut(|local| local.as_mut().and_then(VecDeque::pop_front)) {
                Some(id) => {
                    // Keep one task here, share the rest with idle workers.
                    for surplus in
                        LOCAL.with_borrow_mut(|local| local.as_mut().map(std::mem::take)).into_iter().flatten()
                    {
                        let _ = self.run_queue.send(Some(surplus));
                    }
                    id
                }
                None => match self.receiver.recv_timeout(wait.unwrap_or(Duration::from_millis(50))) {
                    Ok(Some(id)) => id,
                    Ok(None) | Err(RecvTimeoutError::Disconnected) => return,
                    Err(RecvTimeoutError::Timeout) => continue,
                },
            };
            if self.run(&self.tasks[id]) {
                let mut remaining = self.remaining.lock().unwrap_or_else(|p| p.into_inner());
                *remaining -= 1;
                if *remaining == 0 {
                    for _ in 0..workers {
                        let _ = self.run_queue.send(None);
                    }
                }
            }
        }
    }

    /// Runs a task once; returns whether it has just finished.
    fn run(&self, task: &Task) -> bool {
        task.state.store(RUNNING, Ordering::SeqCst);
        let result = {
            let mut body = task.body.lock().unwrap_or_else(|p| p.into_inner());
            match body.as_mut() {
                Some(work) => work.run(&self.timers, task.id),
                None => RunResult::Finished,
            }
        };
        match result {
            RunResult::Finished => {
                task.state.store(DONE, Ordering::SeqCst);
                // Drop the node now: closing files must not wait for the run's end.
                task.body.lock().unwrap_or_else(|p| p.into_inner()).take();
                true
            }
            RunResult::Busy => {
                task.state.store(IDLE, Ordering::SeqCst);
                task.wake();
                false
            }
            RunResult::Waiting => {
                if task.state.compare_exchange(RUNNING, IDLE, Ordering::SeqCst, Ordering::SeqCst).is_err() {
                    // Woken while running: something changed, run again.
                    task.state.store(IDLE, Ordering::SeqCst);
                    task.wake();
                }
                false
            }
        }
    }
}
