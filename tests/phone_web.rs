//! `phone.web` with a real browser: headless Chromium opens the page, its
//! sensors and position are fed through the DevTools protocol, and the MCAP
//! recording (read back by the official Python reader) holds exactly what
//! was fed, at the rate fed, stamped within the measured clock precision.
//! Then the hostile cases over raw sockets.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::{connect, interrupt, python, python_mcap, test_port};
use serde_json::{Value, json};

/// Chromium's DevTools protocol over its WebSocket, one command at a time.
struct DevTools {
    socket: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    next_id: u64,
}

impl DevTools {
    fn connect(url: &str) -> Self {
        let (socket, _) = tungstenite::connect(url).expect("Chromium's DevTools socket");
        if let tungstenite::stream::MaybeTlsStream::Plain(stream) = socket.get_ref() {
            stream.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        }
        Self { socket, next_id: 1 }
    }

    /// Sends a command (to the page's session if given) and waits for its result.
    fn call(&mut self, session: Option<&str>, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let mut command = json!({ "id": id, "method": method, "params": params });
        if let Some(session) = session {
            command["sessionId"] = json!(session);
        }
        self.socket.send(tungstenite::Message::text(command.to_string())).unwrap();
        loop {
            let message = self.socket.read().unwrap_or_else(|e| panic!("{method}: {e}"));
            let Ok(text) = message.to_text() else { continue };
            let reply: Value = serde_json::from_str(text).unwrap();
            if reply["id"] == id {
                assert!(reply.get("error").is_none(), "{method} failed: {reply}");
                return reply["result"].clone();
            }
        }
    }

    /// Evaluates `expression` in the page.
    fn eval(&mut self, session: &str, expression: &str) -> Value {
        let result =
            self.call(Some(session), "Runtime.evaluate", json!({ "expression": expression, "returnByValue": true }));
        result["result"]["value"].clone()
    }
}

/// Starts headless Chromium with DevTools on a free port; its DevTools URL.
fn chromium(profile: &Path) -> Option<(Child, String)> {
    let Some(binary) = ["chromium", "chromium-browser", "google-chrome"]
        .into_iter()
        .find(|b| Command::new(b).arg("--version").output().is_ok_and(|o| o.status.success()))
    else {
        eprintln!("skipped: no Chromium (apt install chromium, or scripts/setup)");
        return None;
    };
    let mut child = Command::new(binary)
        .args(["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run"])
        .arg("--remote-debugging-port=0")
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg("--window-size=480,900")
        .arg("about:blank")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (sender, receiver) = crossbeam_channel::bounded(1);
    let lines = BufReader::new(child.stderr.take().unwrap());
    std::thread::spawn(move || {
        for line in lines.lines().map_while(Result::ok) {
            if let Some(url) = line.split("DevTools listening on ").nth(1) {
                let _ = sender.try_send(url.trim().to_string());
            }
        }
    });
    let url = receiver.recv_timeout(Duration::from_secs(60)).expect("Chromium printed its DevTools URL");
    Some((child, url))
}

fn unix_now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as i64
}

fn flow_graph(dir: &Path, port: u16, extra: &str) -> Child {
    let graph = format!(
        "[nodes.phone]\nop = \"phone.web\"\nport = {port}\ncertificate_dir = \"cert\"\n{extra}\n[nodes.rec]\nop = \"mcap.record\"\npath = \"phone.mcap\"\ninputs.orientation = \"phone.orientation\"\ninputs.acceleration = \"phone.acceleration\"\ninputs.gps = \"phone.gps\"\ninputs.messages = \"phone.gyroscope\"\n[nodes.log]\nop = \"debug.json\"\npath = \"status.json\"\ninputs.in0 = {{ from = \"phone.status\", capacity = 256 }}\n"
    );
    std::fs::write(dir.join("web.toml"), graph).unwrap();
    Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "web.toml"])
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The statuses the run logged.
fn statuses(dir: &Path) -> Vec<Value> {
    let records: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(dir.join("status.json")).unwrap()).unwrap();
    records.into_iter().map(|r| r["value"]["json"].clone()).collect()
}

/// A fed reading: the quaternion of a turn of `i` degrees about up, and
/// vectors that change with `i`. Chromium rounds motion readings (0.1 m/s²,
/// 0.1°/s, against fingerprinting), so the vectors are fed on that grid.
fn reading(i: usize) -> ([f64; 4], [f64; 3], [f64; 3]) {
    let half = (i as f64).to_radians() / 2.0;
    let q = [0.0, 0.0, half.sin(), half.cos()];
    let tenths = |n: i64| n as f64 / 10.0;
    let a = [tenths(3 + i as i64), tenths(-5), tenths(10 - 2 * i as i64)];
    let g = [tenths(i as i64).to_radians(), tenths(-17).to_radians(), tenths(300 + i as i64).to_radians()];
    (q, a, g)
}

#[test]
fn a_browser_streams_its_sensors_and_position_and_the_recording_holds_exactly_them() {
    if !python_mcap() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let Some((mut browser, devtools_url)) = chromium(&dir.path().join("profile")) else { return };
    let port = test_port(40);
    let flow = flow_graph(dir.path(), port, "");
    drop(connect(port));

    let mut devtools = DevTools::connect(&devtools_url);
    devtools.call(None, "Browser.grantPermissions", json!({ "permissions": ["sensors", "geolocation"] }));
    let target = devtools.call(None, "Target.createTarget", json!({ "url": "about:blank" }));
    let attached =
        devtools.call(None, "Target.attachToTarget", json!({ "targetId": target["targetId"], "flatten": true }));
    let session = attached["sessionId"].as_str().unwrap().to_string();
    let page = Some(session.as_str());
    // Sensors read only in a focused page.
    devtools.call(page, "Emulation.setFocusEmulationEnabled", json!({ "enabled": true }));
    for sensor in ["absolute-orientation", "linear-acceleration", "gyroscope"] {
        devtools.call(page, "Emulation.setSensorOverrideEnabled", json!({ "enabled": true, "type": sensor }));
    }
    let fix = json!({ "latitude": -29.7196, "longitude": -53.7148, "accuracy": 4.5, "altitude": 95.0 });
    devtools.call(page, "Emulation.setGeolocationOverride", fix.clone());
    devtools.call(page, "Page.navigate", json!({ "url": format!("http://127.0.0.1:{port}/") }));

    // Connected, and the clock measured by a few round trips.
    let started = Instant::now();
    while devtools.eval(&session, "window.flow && window.flow.state === 'connected' && window.flow.clock !== null")
        != json!(true)
    {
        assert!(started.elapsed() < Duration::from_secs(30), "the page never connected");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(1000));

    // Twenty readings of each sensor, 50 ms apart (20 Hz), each fed between two host clock readings.
    let fed = 20;
    let mut windows = Vec::new();
    for i in 0..fed {
        let (q, a, g) = reading(i);
        let before = unix_now_ns();
        let quaternion = json!({ "quaternion": { "x": q[0], "y": q[1], "z": q[2], "w": q[3] } });
        devtools.call(
            page,
            "Emulation.setSensorOverrideReadings",
            json!({ "type": "absolute-orientation", "reading": quaternion }),
        );
        let xyz = |v: [f64; 3]| json!({ "xyz": { "x": v[0], "y": v[1], "z": v[2] } });
        devtools.call(
            page,
            "Emulation.setSensorOverrideReadings",
            json!({ "type": "linear-acceleration", "reading": xyz(a) }),
        );
        devtools.call(page, "Emulation.setSensorOverrideReadings", json!({ "type": "gyroscope", "reading": xyz(g) }));
        windows.push((before, unix_now_ns()));
        std::thread::sleep(Duration::from_millis(50));
    }
    // A second position, sent as the page hears of it.
    let moved = json!({ "latitude": -29.7200, "longitude": -53.7150, "accuracy": 3.0, "altitude": 96.0 });
    devtools.call(page, "Emulation.setGeolocationOverride", moved);
    std::thread::sleep(Duration::from_millis(500));
    let screenshot = devtools.call(page, "Page.captureScreenshot", json!({ "format": "png" }));
    let png = base64::Engine::decode(&base64::engine::general_purpose::STANDARD, screenshot["data"].as_str().unwrap())
        .unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "a PNG screenshot");
    if std::env::var_os("FLOW_UPDATE_DOCS").is_some() {
        std::fs::write(common::root().join("docs/phone-web.png"), &png).unwrap();
    }
    let page_state =
        devtools.eval(&session, "JSON.stringify(window.flow) + document.hasFocus() + document.visibilityState");
    devtools.call(None, "Browser.close", json!({}));
    let _ = browser.wait();
    interrupt(flow);

    let messages: Vec<Value> =
        serde_json::from_str(&python("dump_mcap.py", &[&dir.path().join("phone.mcap")])).unwrap();
    let on = |topic: &str| messages.iter().filter(|m| m["topic"] == topic).collect::<Vec<_>>();
    let (orientations, accelerations, gyroscopes) =
        (on("/phone/rotation_vector"), on("/phone/linear_acceleration"), on("/phone/gyroscope"));
    // At the rate fed: each reading once, none invented.
    assert_eq!(orientations.len(), fed, "{page_state}");
    assert_eq!(accelerations.len(), fed, "{page_state}");
    assert_eq!(gyroscopes.len(), fed, "{page_state}");
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    let status = statuses(dir.path());
    let clock = status.iter().rev().find(|s| s["event"] == "clock").expect("a clock status");
    let uncertainty_ns = (clock["uncertainty_ms"].as_f64().expect("a measured clock") * 1e6) as i64;
    let (mut errors_ns, mut since_fed_us) = (Vec::new(), Vec::new());
    for i in 0..fed {
        let (q, a, g) = reading(i);
        let o = &orientations[i]["fields"];
        assert!(close(o["x"].as_f64().unwrap(), q[0]) && close(o["z"].as_f64().unwrap(), q[2]), "{i}: {o}");
        assert!(close(o["w"].as_f64().unwrap(), q[3]), "{i}: {o}");
        let l = &accelerations[i]["fields"];
        assert!(close(l["x"].as_f64().unwrap(), a[0]) && close(l["z"].as_f64().unwrap(), a[2]), "{i}: {l}");
        let r = &gyroscopes[i]["fields"];
        assert!(close(r["x"].as_f64().unwrap(), g[0]) && close(r["z"].as_f64().unwrap(), g[2]), "{i}: {r}");
        // Stamped when the reading was fed, on the host's clock, within the measured precision.
        let stamp = orientations[i]["log_time"].as_i64().unwrap();
        let (before, after) = windows[i];
        let error = if stamp < before {
            stamp - before
        } else if stamp > after {
            stamp - after
        } else {
            0
        };
        errors_ns.push(error);
        since_fed_us.push((stamp - before) / 1000);
    }
    let worst = errors_ns.iter().map(|e| e.abs()).max().unwrap();
    // For docs/phone.md: how far each stamp is from the moment its reading was fed.
    eprintln!(
        "stamp minus time fed (µs): {since_fed_us:?}; outside the feeding window (ns): {errors_ns:?}; clock ±{uncertainty_ns} ns"
    );
    assert!(worst <= uncertainty_ns, "stamps outside the clock's ±{uncertainty_ns} ns: {errors_ns:?}");
    // The first position (sent once the socket opened, if taken before) and the second.
    let fixes = on("/phone/gps");
    assert_eq!(fixes.len(), 2, "{page_state}");
    let moved = &fixes[1]["fields"];
    assert!(close(moved["latitude"].as_f64().unwrap(), -29.72) && close(moved["altitude"].as_f64().unwrap(), 96.0));
    let f = &fixes[0]["fields"];
    assert!(
        close(f["latitude"].as_f64().unwrap(), -29.7196) && close(f["longitude"].as_f64().unwrap(), -53.7148),
        "{f}"
    );
    assert!(close(f["altitude"].as_f64().unwrap(), 95.0), "{f}");
    let hello = status.iter().find(|s| s["event"] == "hello").expect("the page named itself");
    assert!(hello["device"].as_str().unwrap().starts_with("web-"), "{hello}");
}

/// A raw WebSocket client of the server, as a hostile one would be.
fn websocket(port: u16) -> tungstenite::WebSocket<TcpStream> {
    let stream = connect(port);
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let (socket, _) = tungstenite::client(format!("ws://127.0.0.1:{port}/ws"), stream).expect("the upgrade");
    socket
}

fn http_get(port: u16, request: &str) -> String {
    let mut stream = connect(port);
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    stream.write_all(request.as_bytes()).unwrap();
    let mut answer = String::new();
    let _ = stream.read_to_string(&mut answer);
    answer
}

#[test]
fn bad_requests_oversize_messages_floods_and_silent_clients_are_counted_and_others_go_on() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(41);
    let flow = flow_graph(dir.path(), port, "idle_timeout_s = 1.5\nmax_message_bytes = 512\nqueue = 64");
    drop(connect(port));
    // The page itself, and the wrong paths and methods.
    assert!(http_get(port, "GET / HTTP/1.1\r\nHost: x\r\n\r\n").contains("AbsoluteOrientationSensor"));
    assert!(http_get(port, "GET /secret HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 404"));
    assert!(http_get(port, "POST / HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 405"));
    assert!(http_get(port, "GET /ws HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 400"));
    assert!(!http_get(port, "\x16\x03\x01garbage that is no TLS handshake\r\n\r\n").contains("HTTP/1.1 200"));
    // A flood, malformed and binary messages, then an oversize one that ends its connection.
    let mut bad = websocket(port);
    for i in 0..2000 {
        let line = format!(r#"{{"type":"gyroscope","t":{i},"values":[0,0,1]}}"#);
        bad.send(tungstenite::Message::text(line)).unwrap();
    }
    bad.send(tungstenite::Message::text("not json")).unwrap();
    bad.send(tungstenite::Message::text(r#"{"type":"pong","id":"x"}"#)).unwrap();
    bad.send(tungstenite::Message::binary(vec![0u8; 16])).unwrap();
    bad.send(tungstenite::Message::text("x".repeat(4096))).unwrap();
    // What the flood left in the queue drains before the good phone speaks.
    std::thread::sleep(Duration::from_millis(500));
    let mut good = websocket(port);
    good.send(tungstenite::Message::text(r#"{"type":"hello","device":"good"}"#)).unwrap();
    // A silent client: closed after idle_timeout_s.
    let _silent = websocket(port);
    // The good phone answers pings and sends samples throughout.
    let until = Instant::now() + Duration::from_millis(3000);
    let mut sent = 0;
    while Instant::now() < until {
        match good.read() {
            Ok(tungstenite::Message::Text(text)) if text.contains("\"ping\"") => {
                let ping: Value = serde_json::from_str(&text).unwrap();
                let pong = json!({ "type": "pong", "id": ping["id"], "t": 1_000 + sent });
                good.send(tungstenite::Message::text(pong.to_string())).unwrap();
                let sample = format!(r#"{{"type":"gyroscope","t":{},"values":[0.5,0,0]}}"#, 1_000 + sent);
                good.send(tungstenite::Message::text(sample)).unwrap();
                sent += 1;
            }
            Ok(_) => {}
            Err(e) => panic!("the good phone was cut off: {e}"),
        }
    }
    assert!(sent >= 3, "pings keep coming");
    drop(good);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(flow);
    let status = statuses(dir.path());
    let last = status.iter().rev().find(|s| s["counts"].is_object()).expect("counts");
    let counts = &last["counts"];
    assert!(counts["bad_requests"].as_u64().unwrap() >= 4, "{counts}");
    assert!(counts["oversize"].as_u64().unwrap() >= 1, "{counts}");
    assert!(counts["malformed"].as_u64().unwrap() >= 3, "{counts}");
    assert!(counts["timed_out"].as_u64().unwrap() >= 1, "{counts}");
    let reasons: Vec<&str> =
        status.iter().filter(|s| s["event"] == "disconnected").filter_map(|s| s["reason"].as_str()).collect();
    assert!(reasons.iter().any(|r| r.contains("max_message_bytes")), "{reasons:?}");
    // The good phone's samples all arrived.
    let messages: Vec<Value> = if python_mcap() {
        serde_json::from_str(&python("dump_mcap.py", &[&dir.path().join("phone.mcap")])).unwrap()
    } else {
        return;
    };
    let good_samples = messages.iter().filter(|m| m["topic"] == "/phone/gyroscope" && m["fields"]["x"] == 0.5).count();
    assert_eq!(good_samples, sent as usize, "every sample of the good phone");
}

#[test]
fn https_with_the_kept_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(42);
    let flow = flow_graph(dir.path(), port, "");
    drop(connect(port));
    // A TLS client that trusts the certificate flow made.
    let pem = std::fs::read(dir.path().join("cert/cert.pem")).expect("the certificate is kept");
    let output = Command::new("python3")
        .args(["-c", "import ssl,sys,urllib.request;c=ssl.create_default_context(cafile=sys.argv[1]);print(urllib.request.urlopen(sys.argv[2],context=c,timeout=10).read().decode())"])
        .arg(dir.path().join("cert/cert.pem"))
        .arg(format!("https://localhost:{port}/"))
        .output()
        .unwrap();
    assert!(!pem.is_empty());
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(String::from_utf8_lossy(&output.stdout).contains("flow phone"));
    interrupt(flow);
}
