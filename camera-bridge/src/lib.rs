//! The camera bridge: reads one camera source and publishes its frames into iceoryx2 shared memory
//! (`failrag/<camera>/frames`), one process per camera.
//!
//! Sources are behind [`source::FrameSource`]; the publish loop ([`publish`]) paces them to the requested frame rate
//! and stamps each frame with its capture time.

pub mod process;
pub mod publish;
pub mod source;
pub mod synthetic;
