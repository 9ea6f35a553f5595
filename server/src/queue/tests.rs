//! The queue driven by fake runners: batching, admission, deadlines, faults and generations.
use super::*;
use std::sync::mpsc;

/// Echoes each scene and records batch sizes; waits for a go signal before each batch, so
/// a test can pile up work while the engine is "busy".
struct Gate {
    go: mpsc::Receiver<()>,
    sizes: mpsc::Sender<usize>,
}

impl BatchRunner for Gate {
    type Scene = u32;
    type Answer = u32;
    fn run(&mut self, scenes: Vec<u32>) -> Result<Vec<Result<u32, ServeError>>, Fatal> {
        let _ = self.go.recv();
        let _ = self.sizes.send(scenes.len());
        Ok(scenes.into_iter().map(Ok).collect())
    }
}

fn start(
    max_batch: usize,
    max_queue: usize,
    delay_ms: u64,
) -> (
    Arc<Queue<u32, u32>>,
    mpsc::Sender<()>,
    mpsc::Receiver<usize>,
) {
    let (go_tx, go) = mpsc::channel();
    let (sizes, sizes_rx) = mpsc::channel();
    let limits = QueueLimits {
        max_batch,
        max_queue,
        max_queue_delay: Duration::from_millis(delay_ms),
    };
    let (q, _) = Queue::start(Gate { go, sizes }, limits, Arc::new(Metrics::new()));
    (q, go_tx, sizes_rx)
}

fn answer(t: Ticket<u32>) -> Delivered<u32> {
    tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap()
        .block_on(t)
        .unwrap()
}

#[test]
fn queued_scenes_form_one_batch_up_to_max_batch() {
    let (q, go, sizes) = start(4, 64, 0);
    let first = q.submit(vec![0], None).unwrap();
    std::thread::sleep(Duration::from_millis(50)); // the engine holds scene 0
    let rest = q.submit((1..7).collect(), None).unwrap();
    for _ in 0..3 {
        go.send(()).unwrap();
    }
    assert_eq!(sizes.recv().unwrap(), 1);
    assert_eq!(sizes.recv().unwrap(), 4);
    assert_eq!(sizes.recv().unwrap(), 2);
    let got: Vec<u32> = first
        .into_iter()
        .chain(rest)
        .map(|t| answer(t).answer.unwrap())
        .collect();
    assert_eq!(got, (0..7).collect::<Vec<_>>());
}

#[test]
fn a_full_queue_refuses_the_whole_request() {
    let (q, go, _sizes) = start(1, 3, 0);
    let _held = q.submit(vec![0], None).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let _queued = q.submit(vec![1, 2], None).unwrap();
    match q.submit(vec![3, 4], None) {
        Err(ServeError::QueueFull {
            queued: 2,
            capacity: 3,
        }) => {}
        other => panic!("expected QueueFull, got {:?}", other.map(|_| ())),
    }
    assert_eq!(q.depth(), 2, "nothing of the refused request was admitted");
    drop(go);
}

#[test]
fn an_expired_deadline_is_dropped_before_compute() {
    let (q, go, sizes) = start(8, 64, 0);
    let _held = q.submit(vec![0], None).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    let late = q
        .submit(vec![1], Some(Instant::now() + Duration::from_millis(10)))
        .unwrap();
    let fine = q.submit(vec![2], None).unwrap();
    std::thread::sleep(Duration::from_millis(30));
    go.send(()).unwrap();
    go.send(()).unwrap();
    assert!(matches!(
        answer(late.into_iter().next().unwrap()).answer,
        Err(ServeError::DeadlineExceeded)
    ));
    assert_eq!(answer(fine.into_iter().next().unwrap()).answer.unwrap(), 2);
    assert_eq!(sizes.recv().unwrap(), 1);
    assert_eq!(
        sizes.recv().unwrap(),
        1,
        "the expired scene was not computed"
    );
    assert_eq!(q.metrics.dropped.with_label_values(&["deadline"]).get(), 1);
}

#[test]
fn close_answers_what_was_admitted_and_refuses_the_rest() {
    let (q, go, _sizes) = start(2, 64, 0);
    let admitted = q.submit(vec![5, 6, 7], None).unwrap();
    q.close();
    assert!(matches!(
        q.submit(vec![8], None),
        Err(ServeError::ShuttingDown)
    ));
    for _ in 0..3 {
        let _ = go.send(());
    }
    let got: Vec<u32> = admitted
        .into_iter()
        .map(|t| answer(t).answer.unwrap())
        .collect();
    assert_eq!(got, vec![5, 6, 7]);
}

/// Fails on scene 13: panics, or (`fatal`) returns a [`Fatal`] as a device fault does.
struct Faulty {
    fatal: bool,
}

impl BatchRunner for Faulty {
    type Scene = u32;
    type Answer = u32;
    fn run(&mut self, scenes: Vec<u32>) -> Result<Vec<Result<u32, ServeError>>, Fatal> {
        if scenes.contains(&13) {
            std::thread::sleep(Duration::from_millis(50)); // let the next request queue up
            if self.fatal {
                return Err(Fatal("injected fault".into()));
            }
            panic!("injected fault");
        }
        Ok(scenes.into_iter().map(Ok).collect())
    }
}

/// The batch that met the fault gets INTERNAL with `says` in it, what was queued
/// UNAVAILABLE, later requests are refused and the fault is published.
fn fails_its_batch_and_the_queue(fatal: bool, says: &str) {
    let limits = QueueLimits {
        max_batch: 1,
        max_queue: 8,
        max_queue_delay: Duration::ZERO,
    };
    let (q, engine) = Queue::start(Faulty { fatal }, limits, Arc::new(Metrics::new()));
    let ok = q.submit(vec![1], None).unwrap();
    assert_eq!(answer(ok.into_iter().next().unwrap()).answer.unwrap(), 1);
    let bad = q.submit(vec![13], None).unwrap();
    std::thread::sleep(Duration::from_millis(10));
    let queued = q.submit(vec![2], None).unwrap();
    match answer(bad.into_iter().next().unwrap()).answer {
        Err(e @ ServeError::Engine(_)) => {
            assert_eq!(e.code(), tonic::Code::Internal);
            let m = e.to_string();
            assert!(m.contains("injected fault") && m.contains(says), "{m}");
        }
        other => panic!("expected an engine error, got {:?}", other.map(|_| ())),
    }
    assert!(matches!(
        answer(queued.into_iter().next().unwrap()).answer,
        Err(ServeError::EngineFailed)
    ));
    assert!(matches!(
        q.submit(vec![3], None),
        Err(ServeError::ShuttingDown)
    ));
    assert_eq!(q.failed().as_deref(), Some("injected fault"));
    engine.join().unwrap();
}

#[test]
fn a_panicking_engine_fails_its_batch_and_the_queue() {
    fails_its_batch_and_the_queue(false, "panicked");
}

#[test]
fn a_fatal_engine_fault_fails_its_batch_and_the_queue() {
    fails_its_batch_and_the_queue(true, "fatal");
}

/// Logs batches and switches, in order.
struct Log(Arc<Mutex<Vec<String>>>, mpsc::Receiver<()>);

impl BatchRunner for Log {
    type Scene = u32;
    type Answer = u32;
    fn run(&mut self, scenes: Vec<u32>) -> Result<Vec<Result<u32, ServeError>>, Fatal> {
        let _ = self.1.recv();
        self.0.lock().unwrap().push(format!("{scenes:?}"));
        Ok(scenes.into_iter().map(Ok).collect())
    }
    fn switch(&mut self, generation: u64) {
        self.0.lock().unwrap().push(format!("switch {generation}"));
    }
}

#[test]
fn a_generation_change_falls_between_batches_and_batches_never_mix() {
    let log = Arc::new(Mutex::new(Vec::new()));
    let (go, gate) = mpsc::channel();
    let limits = QueueLimits {
        max_batch: 8,
        max_queue: 64,
        max_queue_delay: Duration::ZERO,
    };
    let (q, engine) = Queue::start(Log(log.clone(), gate), limits, Arc::new(Metrics::new()));
    let held = q.submit(vec![0], None).unwrap();
    std::thread::sleep(Duration::from_millis(50)); // the engine holds [0]
    let old = q
        .submit_for(0, vec![1, 2], None)
        .unwrap()
        .admitted()
        .unwrap();
    let mut published = None;
    assert_eq!(q.advance_generation(|g| published = Some(g)), 1);
    assert_eq!(published, Some(1));
    assert!(
        q.submit_for(0, vec![9], None).unwrap().admitted().is_none(),
        "a scene validated against the old model is not admitted after the swap"
    );
    let new = q
        .submit_for(1, vec![3, 4], None)
        .unwrap()
        .admitted()
        .unwrap();
    for _ in 0..3 {
        go.send(()).unwrap();
    }
    for t in held.into_iter().chain(old).chain(new) {
        answer(t).answer.unwrap();
    }
    q.close();
    engine.join().unwrap();
    assert_eq!(
        *log.lock().unwrap(),
        ["[0]", "[1, 2]", "switch 1", "[3, 4]"],
        "old scenes finish on the old model, in their own batch; then the switch"
    );
}

#[test]
fn an_idle_engine_switches_at_once() {
    let log = Arc::new(Mutex::new(Vec::new()));
    let (_go, gate) = mpsc::channel();
    let limits = QueueLimits {
        max_batch: 8,
        max_queue: 64,
        max_queue_delay: Duration::ZERO,
    };
    let (q, _engine) = Queue::start(Log(log.clone(), gate), limits, Arc::new(Metrics::new()));
    q.advance_generation(|_| {});
    let end = Instant::now() + Duration::from_secs(5);
    while log.lock().unwrap().is_empty() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(*log.lock().unwrap(), ["switch 1"]);
}

#[test]
fn a_lone_caller_is_not_held_for_the_delay() {
    let (q, go, _sizes) = start(8, 64, 500);
    go.send(()).unwrap();
    let t = Instant::now();
    let one = q.submit(vec![1], None).unwrap();
    answer(one.into_iter().next().unwrap());
    assert!(
        t.elapsed() < Duration::from_millis(400),
        "waited {:?} with nobody else arriving",
        t.elapsed()
    );
}
