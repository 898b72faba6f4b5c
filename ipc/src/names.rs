//! Service names, derived from the camera id. One camera id is one bridge, one frame service and one verdict service.

/// Longest camera id: it must fit in [`crate::FrameHeader::camera_id`].
pub const MAX_CAMERA_ID_LEN: usize = 32;

/// Why a camera id is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CameraIdError {
    #[error("camera id must be 1..={MAX_CAMERA_ID_LEN} bytes, got {} ({id:?})", id.len())]
    Length { id: String },
    #[error("camera id {id:?} contains {found:?}; allowed are letters, digits, '_', '-', '.'")]
    Character { id: String, found: char },
    /// `.` and `..` are made of allowed characters but name a folder's self and parent wherever the id becomes a
    /// path (the capture store keeps a folder per camera).
    #[error("camera id {id:?} is a path's self or parent, not a name")]
    Dots { id: String },
}

/// A camera id is 1–32 bytes of `[A-Za-z0-9_.-]`, and not `.` or `..`, so that it is safe in a service name, a log
/// line and a file name.
pub fn validate_camera_id(camera: &str) -> Result<(), CameraIdError> {
    if camera.is_empty() || camera.len() > MAX_CAMERA_ID_LEN {
        return Err(CameraIdError::Length { id: camera.to_string() });
    }
    if let Some(c) = camera.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))) {
        return Err(CameraIdError::Character { id: camera.to_string(), found: c });
    }
    if camera == "." || camera == ".." {
        return Err(CameraIdError::Dots { id: camera.to_string() });
    }
    Ok(())
}

/// `failrag/<camera>/frames`: frames from the bridge (publish-subscribe and event service).
pub fn frame_service(camera: &str) -> String {
    format!("failrag/{camera}/frames")
}

/// `failrag/<camera>/verdicts`: verdicts from the agent (publish-subscribe and event service).
pub fn verdict_service(camera: &str) -> String {
    format!("failrag/{camera}/verdicts")
}

/// A window's folder in the capture store (`<capture dir>/<camera>/<key>/`): its start wall time in ms since 1970,
/// 13 digits, then its id, so names sort by time. Written by the agent, read by the review page and by verdict
/// clients that publish the window's composite (`failrag-mqtt`), so it is defined once, here.
pub fn capture_window_key(start_wall_ns: u64, window_id: u64) -> String {
    format!("{:013}-{window_id}", start_wall_ns / 1_000_000)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_camera() {
        assert_eq!(frame_service("cell1"), "failrag/cell1/frames");
        assert_eq!(verdict_service("cell1"), "failrag/cell1/verdicts");
    }

    #[test]
    fn camera_ids_are_checked() {
        assert!(validate_camera_id("cell-1.top_cam").is_ok());
        assert!(matches!(validate_camera_id(""), Err(CameraIdError::Length { .. })));
        assert_eq!(validate_camera_id("a/b"), Err(CameraIdError::Character { id: "a/b".into(), found: '/' }));
        assert!(matches!(validate_camera_id(&"x".repeat(33)), Err(CameraIdError::Length { .. })));
        for dots in [".", ".."] {
            assert_eq!(validate_camera_id(dots), Err(CameraIdError::Dots { id: dots.into() }), "{dots}");
        }
        assert!(validate_camera_id("...").is_ok() && validate_camera_id(".cam").is_ok());
    }
}
