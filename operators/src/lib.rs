//! # flow-operators
//!
//! flow's built-in sources, transforms and sinks. Each operator is one module
//! holding its config (doc comments become `flow list`'s reference), its
//! build step, its runtime struct and its tests. [`register_builtin`] is the
//! one list of them all.

#![warn(missing_docs)]

pub mod block_match;
#[cfg(feature = "opencv")]
pub mod calib;
#[cfg(feature = "opencv")]
pub mod capture;
pub mod clock;
#[cfg(feature = "opencv")]
mod cv;
pub mod eval;
pub mod fusion;
pub mod geo;
pub mod layout;
pub mod mcap;
mod output;
pub mod phone;
pub mod sim;
pub mod sinks;
pub mod sources;
#[cfg(feature = "opencv")]
pub mod stereo;
pub mod transforms;
pub mod view;
#[cfg(feature = "opencv")]
pub mod vo;
#[cfg(feature = "zenoh")]
pub mod zenoh;

use flow_engine::Registry;

/// Registers every built-in operator (the vision and camera ones when
/// built with the `opencv` and `v4l` features).
pub fn register_builtin(registry: &mut Registry) {
    registry.register::<sources::counter::Counter>();
    registry.register::<sources::ticker::Ticker>();
    registry.register::<sources::pattern::Pattern>();
    registry.register::<sources::kitti::KittiReplay>();
    registry.register::<sources::euroc::EurocReplay>();
    registry.register::<sources::images::ImagesReplay>();
    #[cfg(feature = "v4l")]
    registry.register::<capture::v4l2::V4l2Stereo>();
    registry.register::<phone::tcp::PhoneTcp>();
    registry.register::<phone::web::PhoneWeb>();
    registry.register::<phone::udp::PhoneUdp>();
    registry.register::<phone::client::PhoneClient>();
    registry.register::<phone::send::PhoneSend>();
    registry.register::<sim::SimRig>();
    registry.register::<transforms::density::DensityFilter>();
    registry.register::<fusion::Fusion>();
    registry.register::<sinks::ply::PlyWrite>();
    registry.register::<sinks::verdicts::VerdictWrite>();
    registry.register::<sinks::trajectory::TrajectoryWrite>();
    #[cfg(feature = "zenoh")]
    {
        registry.register::<zenoh::publish::ZenohPublish>();
        registry.register::<zenoh::subscribe::ZenohSubscribe>();
    }
    #[cfg(feature = "opencv")]
    register_vision(registry);
    registry.register::<transforms::passthrough::Passthrough>();
    registry.register::<transforms::fail::Fail>();
    registry.register::<transforms::scale::Scale>();
    registry.register::<sinks::null::Null>();
    registry.register::<sinks::slow::Slow>();
    registry.register::<sinks::json::Json>();
    registry.register::<mcap::record::McapRecord>();
    registry.register::<mcap::replay::McapReplay>();
    registry.register::<view::live::FoxgloveLive>();
}

/// The operators that need OpenCV.
#[cfg(feature = "opencv")]
fn register_vision(registry: &mut Registry) {
    registry.register::<capture::fake::TestCameras>();
    registry.register::<sources::video::VideoReplay>();
    registry.register::<stereo::rectify::Rectify>();
    registry.register::<stereo::bm::StereoBm>();
    registry.register::<stereo::sgbm::StereoSgbm>();
    registry.register::<vo::StereoVo>();
    registry.register::<stereo::pointcloud::Pointcloud>();
    registry.register::<calib::stereo::CalibrateStereo>();
    registry.register::<calib::imu::CalibrateImu>();
}

/// A registry holding every built-in operator.
pub fn builtin_registry() -> Registry {
    let mut registry = Registry::default();
    register_builtin(&mut registry);
    registry
}
