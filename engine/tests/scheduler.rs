//! The scheduler's guarantees, on graphs of small in-test operators:
//! backpressure without loss, counted drops, deterministic timestamp-ordered
//! merges, zero-copy payloads, failure handling and live lateness.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use flow_engine::metrics::RunReport;
use flow_engine::operator::{Factory, OperatorDescriptor};
use flow_engine::payload::{Image, PixelFormat};
use flow_engine::{
    BuildContext, BuildError, Clock, Message, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec, PortType,
    Registry, RunOptions, Sink, Source, SourceFile, SourceStatus, Timestamp, Transform, compile,
};

type Build = Box<dyn Fn(&toml::Table) -> NodeImpl + Send + Sync>;

struct ClosureFactory(Build);

impl Factory for ClosureFactory {
    fn check(&self, _: &toml::Table, _: &BuildContext) -> Result<(), BuildError> {
        Ok(())
    }
    fn build(&self, params: &toml::Table, _: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok((self.0)(params))
    }
}

fn descriptor(
    name: &str,
    kind: NodeKind,
    inputs: Vec<PortSpec>,
    outputs: Vec<PortSpec>,
    build: Build,
) -> OperatorDescriptor {
    OperatorDescriptor {
        name: name.into(),
        doc: String::new(),
        kind,
        inputs,
        outputs,
        params: Vec::new(),
        origin: "test".into(),
        factory: Arc::new(ClosureFactory(build)),
    }
}

/// What the recording sink saw: (input, stamp, seq, payload).
type Seen = Arc<Mutex<Vec<(usize, i64, u64, Payload)>>>;

/// Sends `count` scalars stamped `offset + i * period` (params given as node
/// parameters are ignored: test operators take their settings from closures).
struct Numbers {
    count: u64,
    period: i64,
    offset: i64,
    next: u64,
    live: bool,
    sent: Arc<AtomicU64>,
}

impl Source for Numbers {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        if self.count > 0 && self.next >= self.count {
            return Ok(SourceStatus::End);
        }
        if self.live {
            std::thread::sleep(Duration::from_millis(1));
        }
        let clock = if self.live { Clock::Host } else { Clock::Dataset };
        out.send_at(
            0,
            Timestamp { nanos: self.offset + self.next as i64 * self.period, clock },
            Payload::Scalar(self.next as f64),
        )?;
        self.next += 1;
        self.sent.fetch_add(1, Ordering::SeqCst);
        Ok(SourceStatus::Continue)
    }
}

/// Forwards messages after a pseudo-random pause, to shake thread timing.
struct Jitter(u64);

impl Transform for Jitter {
    fn process(&mut self, _: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        if self.0 >> 60 == 0 {
            std::thread::sleep(Duration::from_micros(self.0 >> 54 & 0x3ff));
        }
        Ok(out.send(0, msg.payload.clone())?)
    }
}

struct Record {
    seen: Seen,
    delay: Duration,
    /// Checked on every message: how far the source is ahead of this sink.
    in_flight: Option<(Arc<AtomicU64>, Arc<AtomicU64>)>,
}

impl Sink for Record {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        let mut seen = self.seen.lock().unwrap();
        seen.push((input, msg.header.stamp.nanos, msg.header.seq, msg.payload.clone()));
        if let Some((sent, max)) = &self.in_flight {
            let ahead = sent.load(Ordering::SeqCst) - seen.len() as u64;
            max.fetch_max(ahead, Ordering::SeqCst);
        }
        Ok(())
    }
}

struct Fixture {
    registry: Registry,
    seen: Seen,
    sent: Arc<AtomicU64>,
    max_in_flight: Arc<AtomicU64>,
    /// What `sparse` has sent.
    sparse_sent: Arc<AtomicU64>,
}

/// Operators: `src` (10 000 numbers, period 10), `odd` (5 000, period 20,
/// offset 5), `live` (live numbers every ms, until stopped), `silent` (a live
/// source that never sends), `sparse` (stamps 0 and 2 s), `jitter`, `fail` (errors on every 7th),
/// `boom` (panics), `record` (two inputs), `slow` (1 ms per message).
fn fixture() -> Fixture {
    let seen: Seen = Arc::default();
    let sent = Arc::new(AtomicU64::new(0));
    let max_in_flight = Arc::new(AtomicU64::new(0));
    let mut registry = Registry::default();
    let out = || vec![PortSpec::new("out", PortType::Scalar, "")];
    let any_in = || vec![PortSpec::new("in", PortType::Any, "")];
    let numbers = |count, period, offset, live: bool, sent: &Arc<AtomicU64>| -> Build {
        let sent = sent.clone();
        Box::new(move |_| {
            NodeImpl::Source(Box::new(Numbers { count, period, offset, next: 0, live, sent: sent.clone() }))
        })
    };
    let unshared = Arc::new(AtomicU64::new(0));
    registry
        .add(descriptor("src", NodeKind::Source { live: false }, vec![], out(), numbers(10_000, 10, 0, false, &sent)))
        .unwrap();
    registry
        .add(descriptor(
            "odd",
            NodeKind::Source { live: false },
            vec![],
            out(),
            numbers(5_000, 20, 5, false, &unshared),
        ))
        .unwrap();
    registry
        .add(descriptor("live", NodeKind::Source { live: true }, vec![], out(), numbers(0, 1, 0, true, &unshared)))
        .unwrap();
    let sparse_sent = Arc::new(AtomicU64::new(0));
    registry
        .add(descriptor(
            "sparse",
            NodeKind::Source { live: false },
            vec![],
            out(),
            numbers(2, 2_000_000_000, 0, false, &sparse_sent),
        ))
        .unwrap();
    registry
        .add(descriptor(
            "silent",
            NodeKind::Source { live: true },
            vec![],
            out(),
            Box::new(|_| {
                struct Silent;
                impl Source for Silent {
                    fn produce(&mut self, _: &mut Outputs) -> Result<SourceStatus, NodeError> {
                        Ok(SourceStatus::Idle)
                    }
                }
                NodeImpl::Source(Box::new(Silent))
            }),
        ))
        .unwrap();
    let through = |name: &str, make: fn() -> Box<dyn Transform>| {
        descriptor(
            name,
            NodeKind::Transform,
            any_in(),
            vec![PortSpec::like_input("out", "in", "")],
            Box::new(move |_| NodeImpl::Transform(make())),
        )
    };
    registry.add(through("jitter", || Box::new(Jitter(7)))).unwrap();
    registry
        .add(through("fail", || {
            struct FailEvery7(u64);
            impl Transform for FailEvery7 {
                fn process(&mut self, _: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
                    self.0 += 1;
                    if self.0.is_multiple_of(7) {
                        return Err(format!("message {} is unlucky", self.0).into());
                    }
                    Ok(out.send(0, msg.payload.clone())?)
                }
            }
            Box::new(FailEvery7(0))
        }))
        .unwrap();
    registry
        .add(through("boom", || {
            struct Boom;
            impl Transform for Boom {
                fn process(&mut self, _: usize, _: &Message, _: &mut Outputs) -> Result<(), NodeError> {
                    panic!("kaboom")
                }
            }
            Box::new(Boom)
        }))
        .unwrap();
    let record = |name: &str, delay: Duration, seen: &Seen, in_flight: Option<(Arc<AtomicU64>, Arc<AtomicU64>)>| {
        let seen = seen.clone();
        let inputs = vec![PortSpec::new("a", PortType::Any, ""), PortSpec::new("b", PortType::Any, "").optional()];
        descriptor(
            name,
            NodeKind::Sink,
            inputs,
            vec![],
            Box::new(move |_| {
                NodeImpl::Sink(Box::new(Record { seen: seen.clone(), delay, in_flight: in_flight.clone() }))
            }),
        )
    };
    registry.add(record("record", Duration::ZERO, &seen, None)).unwrap();
    registry
        .add(record("slow", Duration::from_micros(200), &seen, Some((sent.clone(), max_in_flight.clone()))))
        .unwrap();
    Fixture { registry, seen, sent, max_in_flight, sparse_sent }
}

fn plan(registry: &Registry, graph: &str) -> flow_engine::Plan {
    let spec = flow_engine::GraphSpec::parse(SourceFile { path: "test.toml".into(), text: graph.into() }).unwrap();
    compile(spec, registry).unwrap_or_else(|e| panic!("{e}"))
}

fn run(fixture: &Fixture, graph: &str) -> RunReport {
    flow_engine::run(&plan(&fixture.registry, graph), &RunOptions::default()).unwrap()
}

/// `src` → a node of `op` (with extra `settings` lines) → `record`.
fn run_through(fixture: &Fixture, op: &str, settings: &str) -> RunReport {
    let graph = format!(
        "[nodes.src]\nop = \"src\"\n[nodes.mid]\nop = \"{op}\"\n{settings}\ninputs.in = \"src.out\"\n[nodes.sink]\nop = \"record\"\ninputs.a = \"mid.out\"\n"
    );
    run(fixture, &graph)
}

fn scalars(seen: &Seen) -> Vec<u64> {
    seen.lock()
        .unwrap()
        .iter()
        .map(|(_, _, _, p)| match p {
            Payload::Scalar(v) => *v as u64,
            other => panic!("unexpected {other:?}"),
        })
        .collect()
}

#[test]
fn block_loses_nothing_and_bounds_what_is_in_flight() {
    let f = fixture();
    let report = run(
        &f,
        r#"
        [nodes.src]
        op = "src"
        [nodes.mid]
        op = "jitter"
        inputs.in = { from = "src.out", capacity = 4, policy = "block" }
        [nodes.sink]
        op = "slow"
        inputs.a = { from = "mid.out", capacity = 4, policy = "block" }
    "#,
    );
    assert_eq!(scalars(&f.seen), (0..10_000).collect::<Vec<_>>());
    assert_eq!(report.total_drops(), 0);
    assert!(report.edges.iter().all(|e| e.counters.high_water <= 4), "{:?}", report.edges);
    // Two queues of 4, plus one message in the hands of each of mid and the
    // sink, plus the one the source is sending: never more than 11 ahead.
    assert!(f.max_in_flight.load(Ordering::SeqCst) <= 11, "{} in flight", f.max_in_flight.load(Ordering::SeqCst));
    assert!(report.node("src").unwrap().blocked_ms > 0.0, "a slow sink must hold the source back");
    assert_eq!(f.sent.load(Ordering::SeqCst), 10_000);
}

fn run_policy(policy: &str) -> (Vec<u64>, u64, u64) {
    let f = fixture();
    let report = run(
        &f,
        &format!(
            r#"
        [nodes.src]
        op = "src"
        [nodes.sink]
        op = "slow"
        inputs.a = {{ from = "src.out", capacity = 2, policy = "{policy}" }}
    "#
        ),
    );
    let edge = &report.edges[0];
    (scalars(&f.seen), edge.counters.offered, edge.counters.dropped)
}

#[test]
fn every_drop_policy_counts_exactly_what_it_drops() {
    for policy in ["drop-oldest", "drop-newest", "latest"] {
        let (received, offered, dropped) = run_policy(policy);
        assert_eq!(offered, 10_000, "{policy}");
        assert!(dropped > 0, "{policy}: a fast source into a slow sink must drop");
        assert_eq!(received.len() as u64 + dropped, offered, "{policy}: every message is received or counted");
        assert!(received.windows(2).all(|w| w[0] < w[1]), "{policy}: order is kept");
        match policy {
            "drop-newest" => assert_eq!(received[..2], [0, 1], "drop-newest keeps what was queued first"),
            _ => assert_eq!(received.last(), Some(&9_999), "{policy} never drops the newest"),
        }
    }
}

const MERGE_GRAPH: &str = r#"
    [nodes.src]
    op = "src"
    [nodes.odd]
    op = "odd"
    [nodes.j1]
    op = "jitter"
    inputs.in = { from = "src.out", capacity = 3 }
    [nodes.j2]
    op = "jitter"
    inputs.in = { from = "odd.out", capacity = 2 }
    [nodes.sink]
    op = "record"
    inputs.a = "j1.out"
    inputs.b = "j2.out"
"#;

#[test]
fn merge_is_in_timestamp_order_and_identical_over_20_runs() {
    let mut first: Option<Vec<(usize, i64, u64)>> = None;
    for _ in 0..20 {
        let f = fixture();
        run(&f, MERGE_GRAPH);
        let order: Vec<(usize, i64, u64)> = f.seen.lock().unwrap().iter().map(|(i, s, q, _)| (*i, *s, *q)).collect();
        assert_eq!(order.len(), 15_000);
        let unsorted = order.windows(2).find(|w| (w[0].1, w[0].0) > (w[1].1, w[1].0));
        assert!(unsorted.is_none(), "sorted by (stamp, input): {unsorted:?}");
        match &first {
            None => first = Some(order),
            Some(expected) => assert_eq!(&order, expected, "every run delivers the same sequence"),
        }
    }
}

#[test]
fn one_producer_feeding_two_inputs_cannot_deadlock_the_merge() {
    // The sink waits on `a` for ordering while `b`'s queue is full: the
    // producer's watermark must release it.
    let f = fixture();
    let report = run(
        &f,
        r#"
        [nodes.src]
        op = "src"
        [nodes.sink]
        op = "record"
        inputs.a = { from = "src.out", capacity = 1 }
        inputs.b = { from = "src.out", capacity = 1 }
    "#,
    );
    assert_eq!(report.node("sink").unwrap().messages_in, 20_000);
}

#[test]
fn payloads_are_shared_not_copied() {
    let pointers: Arc<Mutex<Vec<usize>>> = Arc::default();
    let mut registry = Registry::default();
    let sent = pointers.clone();
    registry
        .add(descriptor(
            "frames",
            NodeKind::Source { live: false },
            vec![],
            vec![PortSpec::new("out", PortType::Image, "")],
            Box::new(move |_| {
                struct Frames(u32, Arc<Mutex<Vec<usize>>>);
                impl Source for Frames {
                    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
                        if self.0 == 10 {
                            return Ok(SourceStatus::End);
                        }
                        let image =
                            Image::packed(1280, 720, PixelFormat::Gray8, Bytes::from(vec![self.0 as u8; 1280 * 720]))?;
                        self.1.lock().unwrap().push(image.data().as_ptr() as usize);
                        out.send_at(0, Timestamp::dataset(self.0 as i64), Payload::Image(image))?;
                        self.0 += 1;
                        Ok(SourceStatus::Continue)
                    }
                }
                NodeImpl::Source(Box::new(Frames(0, sent.clone())))
            }),
        ))
        .unwrap();
    let f = fixture();
    for op in f.registry.iter().filter(|op| op.name == "jitter" || op.name == "record") {
        registry.add((**op).clone()).unwrap();
    }
    let graph = r#"
        [nodes.cam]
        op = "frames"
        [nodes.p1]
        op = "jitter"
        inputs.in = "cam.out"
        [nodes.p2]
        op = "jitter"
        inputs.in = "p1.out"
        [nodes.sink]
        op = "record"
        inputs.a = "p2.out"
        inputs.b = "cam.out"
    "#;
    flow_engine::run(&plan(&registry, graph), &RunOptions::default()).unwrap();
    let at_source = pointers.lock().unwrap().clone();
    let seen = f.seen.lock().unwrap();
    assert_eq!(seen.len(), 20);
    for (input, stamp, _, payload) in seen.iter() {
        let Payload::Image(image) = payload else { panic!("not an image") };
        assert_eq!(image.data().as_ptr() as usize, at_source[*stamp as usize], "input {input} got a copy");
    }
}

#[test]
fn an_operator_error_stops_the_graph_and_names_the_node() {
    let f = fixture();
    let report = run_through(&f, "fail", "");
    assert_eq!(report.failures.len(), 1);
    let failure = &report.failures[0];
    assert_eq!((failure.node.as_str(), failure.error.as_str()), ("mid", "message 7 is unlucky"));
    assert!(report.stopped_early);
    assert_eq!(scalars(&f.seen), (0..6).collect::<Vec<_>>(), "what came before the error reached the sink");
}

#[test]
fn on_error_skip_counts_errors_and_goes_on() {
    let f = fixture();
    let report = run_through(&f, "fail", "on_error = \"skip\"");
    assert!(report.failures.is_empty());
    assert_eq!(report.node("mid").unwrap().errors_skipped, 10_000 / 7);
    assert_eq!(f.seen.lock().unwrap().len(), 10_000 - 10_000 / 7);
}

#[test]
fn a_panic_becomes_the_nodes_error() {
    let report = run_through(&fixture(), "boom", "");
    assert_eq!(report.failures[0].node, "mid");
    assert_eq!(report.failures[0].error, "the operator panicked: kaboom");
}

#[test]
fn a_silent_live_input_does_not_stall_the_merge() {
    let f = fixture();
    let graph = r#"
        [nodes.cam]
        op = "live"
        [nodes.phone]
        op = "silent"
        [nodes.sink]
        op = "record"
        inputs.a = "cam.out"
        inputs.b = { from = "phone.out", lateness_ms = 5 }
    "#;
    let plan = plan(&f.registry, graph);
    assert_eq!(plan.edges[0].policy, flow_engine::queue::Policy::DropOldest, "live edges default to drop-oldest");
    let running = flow_engine::start(&plan, &RunOptions::default()).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    running.stop_token().stop();
    let report = running.wait();
    let sink = report.node("sink").unwrap();
    assert!(sink.messages_in > 10, "only {} messages got through", sink.messages_in);
    assert!(sink.lateness_skips > 0, "moving on must be counted");
}

/// Runs `src` and `sparse` paced into `record`, `sparse` through `slow_path`
/// (its output's name), and checks that the merge did not wait for
/// `sparse`'s second message: `sparse` sends stamp 0, then 2 s in real time
/// later, stamp 2 s. All of `src` (stamps below 0.1 ms) sorts between the two.
fn check_the_merge_does_not_wait_for_the_sparse_input(nodes: &str, slow_path: &str) {
    let f = fixture();
    let graph = format!(
        "[nodes.fast]\nop = \"src\"\n[nodes.slow]\nop = \"sparse\"\n{nodes}\n[nodes.sink]\nop = \"record\"\ninputs.a = \"fast.out\"\ninputs.b = \"{slow_path}\"\n"
    );
    let running =
        flow_engine::start(&plan(&f.registry, &graph), &RunOptions { speed: Some(1.0), ..Default::default() }).unwrap();
    let before_the_second = 10_001;
    while f.seen.lock().unwrap().len() < before_the_second {
        assert!(f.sparse_sent.load(Ordering::SeqCst) < 2, "the merge waited for the paced source's next message");
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(running.wait().failures.is_empty());
    let seen = f.seen.lock().unwrap();
    assert_eq!(seen.len(), 10_002);
    assert!(seen.windows(2).all(|w| w[0].1 <= w[1].1), "still in timestamp order");
}

#[test]
fn a_paced_source_tells_merges_its_next_stamp_before_it_waits_for_it() {
    check_the_merge_does_not_wait_for_the_sparse_input("", "slow.out");
}

#[test]
fn a_transform_waiting_for_input_passes_on_how_far_its_inputs_have_got() {
    // Two transforms between `sparse` and the merge: their watermarks follow
    // their inputs' while they wait, so the merge need not wait for their next output.
    let nodes =
        "[nodes.a]\nop = \"jitter\"\ninputs.in = \"slow.out\"\n[nodes.b]\nop = \"jitter\"\ninputs.in = \"a.out\"\n";
    check_the_merge_does_not_wait_for_the_sparse_input(nodes, "b.out");
}

#[test]
fn stop_drains_and_finishes_every_node() {
    let f = fixture();
    let graph = r#"
        [nodes.cam]
        op = "live"
        [nodes.mid]
        op = "jitter"
        inputs.in = "cam.out"
        [nodes.sink]
        op = "record"
        inputs.a = "mid.out"
    "#;
    let running = flow_engine::start(&plan(&f.registry, graph), &RunOptions::default()).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    running.stop_token().stop();
    let report = running.wait();
    let sent = report.node("cam").unwrap().messages_out;
    let dropped = report.total_drops();
    assert!(sent > 0);
    assert_eq!(report.node("sink").unwrap().messages_in + dropped, sent, "everything sent was delivered or counted");
}

#[test]
fn messages_name_the_port_they_came_to_even_when_earlier_ports_are_unfed() {
    let f = fixture();
    let mut registry = f.registry.clone();
    let seen = f.seen.clone();
    let inputs = vec![PortSpec::new("first", PortType::Any, "").optional(), PortSpec::new("second", PortType::Any, "")];
    registry
        .add(descriptor(
            "second_only",
            NodeKind::Sink,
            inputs,
            vec![],
            Box::new(move |_| {
                NodeImpl::Sink(Box::new(Record { seen: seen.clone(), delay: Duration::ZERO, in_flight: None }))
            }),
        ))
        .unwrap();
    let graph = "[nodes.src]\nop = \"odd\"\n[nodes.sink]\nop = \"second_only\"\ninputs.second = \"src.out\"\n";
    flow_engine::run(&plan(&registry, graph), &RunOptions::default()).unwrap();
    let seen = f.seen.lock().unwrap();
    assert_eq!(seen.len(), 5_000);
    assert!(seen.iter().all(|(input, ..)| *input == 1), "port 1, not the first connected input");
}
