//! The phone apps people already have, each replayed as the app sends it:
//! NMEA and HyperIMU over UDP (`phone.udp`), HyperIMU's JSON over TCP
//! (`phone.tcp`), SensorServer's WebSocket and GPS2IP's TCP stream as
//! servers flow connects to (`phone.client`, reconnecting), and Sensor
//! Logger's HTTP pushes (`phone.web`).

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, UdpSocket};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::{connect, interrupt, test_port};
use serde_json::Value;

/// Runs `node` (a phone source named `phone`) into a log of every output.
fn run_logging(dir: &Path, node: &str) -> Child {
    let graph = format!(
        "[nodes.phone]\n{node}\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"phone.orientation\"\ninputs.in1 = \"phone.gps\"\ninputs.in2 = {{ from = \"phone.status\", capacity = 256 }}\ninputs.in3 = \"phone.acceleration\"\n[nodes.imu]\nop = \"debug.json\"\npath = \"imu.json\"\ninputs.in0 = \"phone.gyroscope\"\n"
    );
    std::fs::write(dir.join("phone.toml"), graph).unwrap();
    Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "phone.toml"])
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// What was logged on `input`, and the last status counts.
struct Logged(Vec<Value>);

impl Logged {
    /// The main log, and the gyroscope's as input `gyro`.
    fn read(dir: &Path) -> Self {
        let read = |name: &str| -> Vec<Value> {
            serde_json::from_str(&std::fs::read_to_string(dir.join(name)).unwrap()).unwrap()
        };
        let mut records = read("out.json");
        records.extend(read("imu.json").into_iter().map(|mut r| {
            r["input"] = "gyro".into();
            r
        }));
        Logged(records)
    }

    fn on(&self, input: &str) -> Vec<&Value> {
        self.0.iter().filter(|r| r["input"] == input).map(|r| &r["value"]).collect()
    }

    fn statuses(&self) -> Vec<&Value> {
        self.on("in2").into_iter().map(|v| &v["json"]).collect()
    }

    fn counts(&self) -> Value {
        self.statuses().iter().rev().find(|s| s["counts"].is_object()).map_or(Value::Null, |s| s["counts"].clone())
    }
}

/// Waits until a UDP server answers nothing but exists: flow logs before it listens, so retry a probe.
fn wait_for_udp(port: u16) {
    for _ in 0..300 {
        if UdpSocket::bind(("127.0.0.1", port)).is_err() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("phone.udp never listened on {port}");
}

#[test]
fn nmea_and_hyperimu_datagrams_each_sender_a_phone() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(60);
    let node = format!(
        "op = \"phone.udp\"\nport = {port}\nidle_timeout_s = 0.5\nmax_datagram_bytes = 1024\nhyperimu_columns = [\"timestamp\", \"rotation_vector\", \"linear_acceleration\", \"gyroscope\"]"
    );
    let flow = run_logging(dir.path(), &node);
    wait_for_udp(port);
    // A GPS forwarder: one epoch of sentences per datagram, as NMEA over UDP is sent.
    let gps = UdpSocket::bind("127.0.0.1:0").unwrap();
    for second in 0..3 {
        let epoch = [
            format!("$GPGGA,1235{second:02},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
            "$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39".into(),
            "$GPGSV,3,1,11,03,03,111,00,04,15,270,00,06,01,010,00,13,06,292,00*74".into(),
            "$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48".into(),
            format!("$GPGLL,4807.038,N,01131.000,E,1235{second:02},A,A"),
        ];
        gps.send_to(format!("{}\r\n", epoch.join("\r\n")).as_bytes(), ("127.0.0.1", port)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }
    // HyperIMU: a CSV packet per datagram, timestamp first.
    let imu = UdpSocket::bind("127.0.0.1:0").unwrap();
    for i in 0..10 {
        let t = 1_518_819_953_744u64 + i * 20;
        let packet = format!("{t},0.0,0.0,0.3826834,0.1,-0.2,0.3,0.01,0.02,0.03\r\n");
        imu.send_to(packet.as_bytes(), ("127.0.0.1", port)).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    // Bad datagrams: oversize, a short CSV line, garbage.
    imu.send_to(&[b'x'; 2000], ("127.0.0.1", port)).unwrap();
    imu.send_to(b"1518819953744,1,2\r\n", ("127.0.0.1", port)).unwrap();
    imu.send_to(&[0xff, 0xfe, 0x00, 0x10], ("127.0.0.1", port)).unwrap();
    // Silent, both phones are let go, their counts in the status.
    std::thread::sleep(Duration::from_millis(1500));
    interrupt(flow);
    let logged = Logged::read(dir.path());
    // GGA and GLL of three epochs; the GLL's accuracy from the GSA, its speed from the VTG.
    let fixes = logged.on("in1");
    assert_eq!(fixes.len(), 6, "{fixes:?}");
    let gll = fixes.iter().find(|f| f["speed_mps"].is_number()).expect("a fix with the VTG's speed");
    assert!((gll["speed_mps"].as_f64().unwrap() - 10.2 / 3.6).abs() < 1e-9, "{gll}");
    assert_eq!(gll["accuracy_m"], 1.3 * 5.0);
    assert_eq!(logged.on("in0").len(), 10, "every HyperIMU rotation vector");
    assert_eq!(logged.on("in3").len(), 10);
    assert_eq!(logged.on("gyro").len(), 10);
    let counts = logged.counts();
    assert_eq!(counts["connections"], 2, "two senders, two phones: {counts}");
    assert_eq!(counts["oversize"], 1, "{counts}");
    assert!(counts["unsupported"].as_u64().unwrap() >= 3, "the GSVs: {counts}");
    assert!(counts["malformed"].as_u64().unwrap() >= 2, "{counts}");
}

#[test]
fn hyperimu_json_over_tcp() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(61);
    let flow = run_logging(dir.path(), &format!("op = \"phone.tcp\"\nport = {port}"));
    let mut phone = connect(port);
    for i in 0..5 {
        let t = 1_518_819_953_744u64 + i * 100;
        writeln!(phone, r#"{{"os":"hyperimu","Timestamp":{t},"BMI160 Gyroscope":[0.01,0.02,0.03],"Rotation Vector Sensor":[0.0,0.0,0.3826834],"GPS":[-29.7196,-53.7148,95.0]}}"#).unwrap();
    }
    drop(phone);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(flow);
    let logged = Logged::read(dir.path());
    assert_eq!((logged.on("in0").len(), logged.on("in1").len(), logged.on("gyro").len()), (5, 5, 5));
}

/// The next connection to `listener`, within 30 s (flow may have failed to start).
fn accept(listener: &TcpListener) -> std::net::TcpStream {
    listener.set_nonblocking(true).unwrap();
    let started = std::time::Instant::now();
    loop {
        match listener.accept() {
            Ok((stream, _)) => {
                stream.set_nonblocking(false).unwrap();
                return stream;
            }
            Err(_) if started.elapsed() < Duration::from_secs(30) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("flow never connected: {e}"),
        }
    }
}

/// A fake SensorServer: answers the WebSocket upgrade on `/sensors/connect`
/// and `/gps`, sends what the app sends, then drops the connection.
fn sensor_server(listener: &TcpListener, rounds: usize) -> Vec<String> {
    let mut paths = Vec::new();
    for round in 0..rounds {
        for _ in 0..2 {
            let stream = accept(listener);
            let mut path = String::new();
            let mut socket =
                tungstenite::accept_hdr(stream, |request: &tungstenite::handshake::server::Request, response| {
                    path = request.uri().to_string();
                    Ok(response)
                })
                .unwrap();
            if path.starts_with("/gps") {
                let fix = format!(
                    r#"{{"longitude":-53.7148,"latitude":-29.7196,"altitude":95.0,"bearing":12.5,"accuracy":4.0,"speed":1.5,"time":{},"lastKnowLocation":false}}"#,
                    1_698_501_145_514u64 + round as u64 * 1000
                );
                socket.send(tungstenite::Message::text(fix)).unwrap();
            } else {
                for i in 0..5u64 {
                    let t = 3_925_657_519_043_709u64 + (round as u64 * 5 + i) * 10_000_000;
                    let rv = format!(
                        r#"{{"values":[0.0,0.0,0.3826834,0.9238795,0.05],"timestamp":{t},"accuracy":3,"type":"android.sensor.rotation_vector"}}"#
                    );
                    let gyro = format!(
                        r#"{{"values":[0.01,0.02,0.03],"timestamp":{t},"accuracy":3,"type":"android.sensor.gyroscope"}}"#
                    );
                    socket.send(tungstenite::Message::text(rv)).unwrap();
                    socket.send(tungstenite::Message::text(gyro)).unwrap();
                }
            }
            std::thread::sleep(Duration::from_millis(100));
            paths.push(path);
            // The phone goes away: flow connects again.
            drop(socket);
        }
    }
    paths
}

#[test]
fn sensor_server_is_connected_to_and_reconnected_after_it_goes_away() {
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let flow = run_logging(
        dir.path(),
        &format!("op = \"phone.client\"\nurl = \"ws://127.0.0.1:{port}\"\nmax_backoff_s = 1.0"),
    );
    let paths = sensor_server(&listener, 2);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(flow);
    assert!(
        paths.iter().any(|p| p.starts_with("/sensors/connect?types=%5B%22android.sensor.rotation_vector%22")),
        "{paths:?}"
    );
    assert!(paths.iter().any(|p| p == "/gps"), "{paths:?}");
    let logged = Logged::read(dir.path());
    assert_eq!(logged.on("in0").len(), 10, "both rounds' rotation vectors");
    assert_eq!(logged.on("gyro").len(), 10);
    assert_eq!(logged.on("in1").len(), 2, "a fix each round");
    let connected = logged.statuses().iter().filter(|s| s["event"] == "connected").count();
    assert!(connected >= 4, "two streams, connected twice each: {connected}");
}

#[test]
fn gps2ip_is_read_as_a_tcp_server_of_nmea() {
    let dir = tempfile::tempdir().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let flow = run_logging(dir.path(), &format!("op = \"phone.client\"\nurl = \"tcp://127.0.0.1:{port}\""));
    for round in 0..2 {
        let mut stream = accept(&listener);
        for second in 0..3 {
            let rmc = format!("$GPRMC,12351{second},A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W");
            write!(stream, "{rmc}\r\n$GPGGA,12351{second},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,\r\n")
                .unwrap();
        }
        stream.flush().unwrap();
        std::thread::sleep(Duration::from_millis(100 + round * 100));
    }
    std::thread::sleep(Duration::from_millis(300));
    interrupt(flow);
    let logged = Logged::read(dir.path());
    assert_eq!(logged.on("in1").len(), 12, "RMC and GGA, three epochs, twice");
}

#[test]
fn sensor_logger_pushes_are_taken_and_bad_ones_answered() {
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(62);
    let flow =
        run_logging(dir.path(), &format!("op = \"phone.web\"\nport = {port}\nhttps = false\nmax_push_bytes = 4096"));
    let post = |body: &str| {
        let mut stream = connect(port);
        stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        write!(stream, "POST /sensorlogger HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len()).unwrap();
        let mut answer = String::new();
        let _ = stream.read_to_string(&mut answer);
        answer
    };
    for batch in 0..3u64 {
        let t = 1_698_501_144_401_773_000u64 + batch * 1_000_000_000;
        let body = format!(
            r#"{{"messageId":{batch},"sessionId":"s","deviceId":"pixel","payload":[{{"name":"orientation","time":{t},"values":{{"qx":0.0,"qy":0.0,"qz":0.3826834,"qw":0.9238795,"roll":0,"pitch":0,"yaw":0.78}}}},{{"name":"accelerometer","time":{t},"values":{{"x":0.1,"y":-0.2,"z":0.3}}}},{{"name":"location","time":{t},"values":{{"latitude":-29.7196,"longitude":-53.7148,"altitude":95,"speed":1.2,"bearing":-1,"horizontalAccuracy":4.5}}}},{{"name":"barometer","time":{t},"values":{{"pressure":1013.2}}}}]}}"#
        );
        let answer = post(&body);
        assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    }
    assert!(post("not json").starts_with("HTTP/1.1 400"));
    // Too long, by its head alone.
    let mut stream = connect(port);
    write!(stream, "POST /sensorlogger HTTP/1.1\r\nContent-Length: 5000\r\n\r\n").unwrap();
    let mut answer = String::new();
    let _ = stream.read_to_string(&mut answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    std::thread::sleep(Duration::from_millis(300));
    interrupt(flow);
    let logged = Logged::read(dir.path());
    assert_eq!((logged.on("in0").len(), logged.on("in1").len(), logged.on("in3").len()), (3, 3, 3));
    let connected = logged.statuses().iter().filter(|s| s["event"] == "connected").count();
    assert_eq!(connected, 1, "one phone across its pushes");
}
