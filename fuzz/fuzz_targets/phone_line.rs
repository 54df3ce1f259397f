//! The phone protocol's line parser, and those of the apps' formats, must
//! refuse, never panic on, any input.

#![no_main]

use flow_operators::phone::apps;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let line = String::from_utf8_lossy(data);
    let _ = flow_operators::phone::protocol::parse_line(&line);
    let _ = apps::sensor_server(&line, Some("android.sensor.gyroscope"));
    let columns = [apps::HyperImuColumn::Timestamp, apps::HyperImuColumn::Gps];
    let _ = apps::hyperimu_csv(&line, &columns);
    if let Ok(push) = apps::SensorLoggerPush::parse(data) {
        push.samples().for_each(drop);
    }
});
