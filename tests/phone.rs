//! `phone.tcp` over real loopback sockets: valid, malformed, oversize and
//! random lines, a disconnect and a reconnect; what was recorded stays valid.

mod common;

use std::io::Write;
use std::time::Duration;

use common::{connect, stderr, test_port};

#[test]
fn a_phone_streams_disconnects_and_reconnects_and_bad_lines_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(0);
    let graph = format!(
        "[nodes.phone]\nop = \"phone.tcp\"\nport = {port}\nmax_line_bytes = 512\nidle_exit_s = 1.0\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"phone.orientation\"\ninputs.in1 = \"phone.gps\"\ninputs.in2 = {{ from = \"phone.status\", capacity = 64 }}\ninputs.in3 = \"phone.acceleration\"\n[nodes.imu]\nop = \"debug.json\"\npath = \"imu.json\"\ninputs.in0 = \"phone.gyroscope\"\ninputs.in1 = \"phone.magnetic_field\"\n[nodes.rec]\nop = \"mcap.record\"\npath = \"phone.mcap\"\ninputs.messages = \"phone.gyroscope\"\n"
    );
    std::fs::write(dir.path().join("phone.toml"), graph).unwrap();
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "phone.toml"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The phone's clock starts at 1 s; samples 10 ms apart.
    let mut phone = connect(port);
    writeln!(phone, r#"{{"type":"hello","device":"pixel"}}"#).unwrap();
    for i in 0..50 {
        let t = 1_000_000_000 + i * 10_000_000;
        writeln!(phone, r#"{{"type":"rotation_vector","t":{t},"values":[0,0,0.3826834,0.9238795],"accuracy":0.05}}"#)
            .unwrap();
        writeln!(phone, r#"{{"type":"linear_acceleration","t":{t},"values":[0.1,0.0,-0.2]}}"#).unwrap();
        writeln!(phone, r#"{{"type":"gyroscope","t":{t},"values":[0.01,-0.02,0.5]}}"#).unwrap();
        if i % 5 == 0 {
            writeln!(phone, r#"{{"type":"magnetometer","t":{t},"values":[22.5,-5.0,-40.25]}}"#).unwrap();
        }
        // Sent as a phone sends them, as they are measured.
        std::thread::sleep(Duration::from_millis(10));
    }
    // Malformed, oversize and random bytes: counted, nothing else.
    writeln!(phone, "{{\"type\":\"rotation_vector\",\"t\":1,\"values\":[9,9]}}").unwrap();
    writeln!(phone, "not json at all").unwrap();
    writeln!(phone, "{}", "x".repeat(10_000)).unwrap();
    let mut noise = 12345u64;
    let garbage: Vec<u8> = (0..4000)
        .map(|_| {
            noise = noise.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (noise >> 56) as u8
        })
        .collect();
    phone.write_all(&garbage).unwrap();
    writeln!(phone).unwrap();
    writeln!(phone, "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47").unwrap();
    drop(phone);
    // Reconnect: the same phone goes on.
    std::thread::sleep(Duration::from_millis(200));
    let mut phone = connect(port);
    writeln!(phone, r#"{{"type":"gps","t":2000000000,"lat":-29.72,"lon":-53.71,"alt":95.0,"accuracy":4.0}}"#).unwrap();
    drop(phone);
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    let on = |input: &str| records.iter().filter(|r| r["input"] == input).collect::<Vec<_>>();
    assert_eq!(on("in0").len(), 50, "every rotation vector");
    assert_eq!(on("in3").len(), 50, "every linear acceleration");
    assert_eq!(on("in1").len(), 2, "the NMEA fix and the JSON fix");
    // Gyroscope and magnetometer lines have outputs of their own, typed messages.
    let imu: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("imu.json")).unwrap()).unwrap();
    let imu_on = |input: &str| imu.iter().filter(|r| r["input"] == input).collect::<Vec<_>>();
    let gyro = imu_on("in0");
    assert_eq!(gyro.len(), 50, "every gyroscope sample");
    assert_eq!(gyro[0]["type"], "gyroscope");
    assert_eq!(gyro[0]["value"]["json"], serde_json::json!({ "x": 0.01, "y": -0.02, "z": 0.5 }));
    let magnetic = imu_on("in1");
    assert_eq!(magnetic.len(), 10);
    assert_eq!(magnetic[0]["value"]["schema"], "flow.MagneticField");
    assert_eq!(magnetic[0]["value"]["json"]["z"], -40.25);
    let info = common::flow_in(dir.path(), &["mcap-info", "phone.mcap"]);
    assert!(info.status.success(), "{}", stderr(&info));
    let info = common::stdout(&info);
    assert!(info.contains("/phone/gyroscope") && info.contains("flow.Gyroscope"), "recorded with its schema:\n{info}");
    let events: Vec<&serde_json::Value> = on("in2").iter().map(|r| &r["value"]["json"]).collect();
    let kinds: Vec<&str> = events.iter().map(|e| e["event"].as_str().unwrap()).collect();
    assert_eq!(kinds.iter().filter(|k| **k == "connected").count(), 2, "{kinds:?}");
    assert_eq!(kinds.iter().filter(|k| **k == "disconnected").count(), 2, "{kinds:?}");
    assert!(kinds.contains(&"hello") && kinds.contains(&"clock"), "{kinds:?}");
    let end = events.iter().find(|e| e["event"] == "end").expect("an end status");
    // The 10 kB line, and any stretch of the random bytes longer than 512 between newlines.
    assert!(end["counts"]["oversize"].as_u64().unwrap() >= 1, "{end}");
    assert!(end["counts"]["malformed"].as_u64().unwrap() >= 2, "{end}");
    // Stamped on the host clock: consecutive samples keep their 10 ms spacing.
    let stamps: Vec<i64> = on("in0").iter().map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    let spacing: Vec<i64> = stamps.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(spacing.iter().filter(|s| (**s - 10_000_000).abs() < 1_000_000).count() > 40, "{spacing:?}");
    assert!(on("in0").iter().all(|r| r["clock"] == "host"), "host clock");
}

#[test]
fn a_bad_bind_address_is_explained() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bad.toml"),
        "[nodes.phone]\nop = \"phone.tcp\"\nbind = \"not-an-address\"\n[nodes.sink]\nop = \"null\"\ninputs.in = \"phone.gps\"\n",
    )
    .unwrap();
    let output = common::flow_in(dir.path(), &["check", "bad.toml"]);
    assert!(!output.status.success());
    assert!(stderr(&output).contains("`not-an-address` is not an IP address"), "{}", stderr(&output));
}

/// Starts `phone.tcp` on `bind`:`port` with `extra` parameters, logging fixes and statuses.
fn phone_server(dir: &std::path::Path, bind: &str, port: u16, extra: &str) -> std::process::Child {
    let graph = format!(
        "[nodes.phone]\nop = \"phone.tcp\"\nbind = \"{bind}\"\nport = {port}\nidle_exit_s = 1.5\n{extra}\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"phone.gps\"\ninputs.in1 = {{ from = \"phone.status\", capacity = 256 }}\n"
    );
    std::fs::write(dir.join("phone.toml"), graph).unwrap();
    std::process::Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "phone.toml"])
        .current_dir(dir)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for the server to end by itself; the fixes it logged and its final counts.
fn end_counts(server: std::process::Child, dir: &std::path::Path) -> (usize, serde_json::Value) {
    let output = server.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out.json")).unwrap()).unwrap();
    let fixes = records.iter().filter(|r| r["input"] == "in0").count();
    let end = records.iter().find(|r| r["value"]["json"]["event"] == "end").expect("an end status");
    (fixes, end["value"]["json"]["counts"].clone())
}

const FIX: &str = r#"{"type":"gps","t":1000,"lat":-29.72,"lon":-53.71,"accuracy":4.0}"#;

#[test]
fn silent_connections_time_out_and_free_their_slots_for_real_phones() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(2);
    let server = phone_server(dir.path(), "127.0.0.1", port, "max_connections = 4\nidle_timeout_s = 0.5");
    // Four connections that never send a line (idle, or half-open after a
    // partial line), holding every slot.
    let mut silent: Vec<std::net::TcpStream> = (0..4).map(|_| connect(port)).collect();
    silent[0].write_all(b"{\"type\":").unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let mut refused = connect(port);
    let mut answer = String::new();
    std::io::Read::read_to_string(&mut refused, &mut answer).unwrap();
    assert!(answer.contains("too many phones connected"), "{answer:?}");
    // Once they time out, a real phone gets in and is heard.
    std::thread::sleep(Duration::from_millis(900));
    let mut phone = connect(port);
    writeln!(phone, "{FIX}").unwrap();
    drop(phone);
    let (fixes, counts) = end_counts(server, dir.path());
    drop(silent);
    assert_eq!(fixes, 1, "the real phone's fix: {counts}");
    assert_eq!(counts["timed_out"], 4, "{counts}");
    assert_eq!(counts["refused"], 1, "{counts}");
}

#[test]
fn a_last_line_without_newline_counts_and_unsupported_nmea_is_not_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(3);
    let server = phone_server(dir.path(), "127.0.0.1", port, "");
    let mut phone = connect(port);
    writeln!(phone, "$GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00*74").unwrap();
    phone.write_all(b"{\"type\":\"hello\",\"device\":\"\xff\xfe\"}\n").unwrap();
    write!(phone, "{FIX}").unwrap();
    drop(phone);
    let (fixes, counts) = end_counts(server, dir.path());
    assert_eq!(fixes, 1, "the unterminated last line is read: {counts}");
    assert_eq!(counts["unsupported"], 1, "GSV: {counts}");
    assert_eq!(counts["malformed"], 1, "the invalid UTF-8 hello: {counts}");
}

#[test]
fn the_server_binds_ipv6_loopback() {
    if std::net::TcpListener::bind("[::1]:0").is_err() {
        eprintln!("skipped: this machine has no IPv6 loopback");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(4);
    let server = phone_server(dir.path(), "::1", port, "");
    let started = std::time::Instant::now();
    let mut phone = loop {
        match std::net::TcpStream::connect(("::1", port)) {
            Ok(stream) => break stream,
            Err(_) if started.elapsed().as_secs() < 30 => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => panic!("the server never listened on [::1]:{port}: {e}"),
        }
    };
    writeln!(phone, "{FIX}").unwrap();
    drop(phone);
    assert_eq!(end_counts(server, dir.path()).0, 1);
}

#[test]
fn phone_replay_plays_a_recording_into_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let sim = common::flow_in(
        dir.path(),
        &["sim", "parking-loop", "--seconds", "2", "--width", "32", "--height", "24", "-o", "rec.mcap", "-q"],
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    let port = test_port(1);
    let graph = format!(
        "[nodes.phone]\nop = \"phone.tcp\"\nport = {port}\nidle_exit_s = 1.0\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = {{ from = \"phone.orientation\", capacity = 1024 }}\ninputs.in1 = {{ from = \"phone.gps\", capacity = 64 }}\ninputs.in2 = {{ from = \"phone.acceleration\", capacity = 1024 }}\n"
    );
    std::fs::write(dir.path().join("server.toml"), graph).unwrap();
    let server = std::process::Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "server.toml"])
        .current_dir(dir.path())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let to = format!("127.0.0.1:{port}");
    let replay = common::flow_in(dir.path(), &["phone-replay", "rec.mcap", "--to", &to, "--speed", "4", "-q"]);
    assert!(replay.status.success(), "{}", stderr(&replay));
    let output = server.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    let count = |input: &str| records.iter().filter(|r| r["input"] == input).count();
    assert_eq!((count("in0"), count("in1"), count("in2")), (200, 2, 200), "100 Hz for 2 s and two fixes");
}

#[test]
fn a_quiet_phone_does_not_hold_back_a_merge_with_a_faster_input() {
    // Ticks at 50 Hz merged with the phone's GPS, which sends nothing: the
    // phone tells the graph how far its time has got, so no tick waits for a
    // fix. Without that, each tick would wait out the 5 s lateness bound.
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(6);
    let graph = format!(
        "[nodes.ticks]\nop = \"test.ticker\"\nrate_hz = 50.0\ncount = 20\n[nodes.phone]\nop = \"phone.tcp\"\nport = {port}\nidle_exit_s = 1.0\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"ticks.out\"\ninputs.in1 = {{ from = \"phone.gps\", lateness_ms = 5000 }}\n"
    );
    std::fs::write(dir.path().join("quiet.toml"), graph).unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", "--metrics", "metrics.json", "quiet.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
    let log = metrics["nodes"].as_array().unwrap().iter().find(|n| n["name"] == "log").unwrap();
    assert_eq!(log["messages_in"], 20, "{log}");
    assert_eq!(log["lateness_skips"], 0, "no tick waited for the phone: {log}");
}

#[test]
fn a_sample_later_than_max_delay_is_counted_and_keeps_the_order() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(7);
    let server = phone_server(dir.path(), "127.0.0.1", port, "max_delay_ms = 50");
    let mut phone = connect(port);
    writeln!(phone, r#"{{"type":"gps","t":1000000000,"lat":-29.72,"lon":-53.71}}"#).unwrap();
    // Taken 10 ms after the first by the phone's clock, but arriving 300 ms
    // later: past the 50 ms the graph was promised.
    std::thread::sleep(Duration::from_millis(300));
    writeln!(phone, r#"{{"type":"gps","t":1010000000,"lat":-29.72,"lon":-53.71}}"#).unwrap();
    drop(phone);
    let (fixes, counts) = end_counts(server, dir.path());
    assert_eq!(fixes, 2, "a late sample is kept: {counts}");
    assert_eq!(counts["late"], 1, "{counts}");
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    let stamps: Vec<i64> =
        records.iter().filter(|r| r["input"] == "in0").map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    assert!(stamps[1] - stamps[0] >= 200_000_000, "stamped at the promise, not 10 ms after the first: {stamps:?}");
}
