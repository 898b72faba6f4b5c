//! The camera bridge: reads one camera source and publishes its frames into iceoryx2 shared memory
//! (`failrag/<camera>/frames`), one process per camera.
//!
//! Sources are behind [`source::FrameSource`]: folders ([`dir`]), synthetic scenes ([`synthetic`]), and video files,
//! network streams and V4L2 devices through an ffmpeg child process ([`ffmpeg`], its URL credentials in [`url`]);
//! [`open::open_source`] picks one from the `--source` spec. The publish loop ([`publish`]) paces a
//! replay to the requested frame rate, or drops a live source's frames down to it (never duplicating one), and
//! stamps each frame with its capture time. [`metrics`] serves its counters to Prometheus (`--metrics`).
//!
//! Several cameras run as several bridge processes (the systemd template unit `failrag-camera-bridge@<camera>`):
//! one camera's stalled stream, crash or restart then never touches another's frames.

pub mod config;
pub mod dir;
pub mod ffmpeg;
pub mod metrics;
pub mod open;
pub mod publish;
pub mod source;
pub mod synthetic;
pub mod url;
