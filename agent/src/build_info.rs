//! What `--version` says: the release, the git revision and profile of the build, the kernels this CPU runs, and the
//! versions of the formats the binary reads and writes, so that a support question starts from the exact build.

/// The release (workspace version), as `failrag-agent -V` prints it.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
/// The git revision the binary was built from (12 hex digits), or `unknown` for a build outside git.
pub const GIT_REV: &str = env!("FAILRAG_GIT_REV");
/// The cargo profile of the build: `release` for a package, `debug` for a developer's build.
pub const PROFILE: &str = env!("FAILRAG_BUILD_PROFILE");

/// `failrag-agent --version`: one fact per line.
pub fn long_version() -> String {
    let (f32_kernel, int8_kernel) = failrag_clip::kernels_in_use();
    format!(
        "{VERSION}\n\
         git revision   {GIT_REV}\n\
         build profile  {PROFILE} ({arch}-{os})\n\
         kernels        f32 {f32_kernel}, int8 {int8_kernel}, index search {search} (on this CPU)\n\
         index format   {major}.{minor}\n\
         verdict        layout {layout}, schema {schema}; frame layout {frame}; compositor {compositor}",
        arch = std::env::consts::ARCH,
        os = std::env::consts::OS,
        search = failrag_index::search_kernel(),
        major = failrag_index::FORMAT_MAJOR,
        minor = failrag_index::FORMAT_MINOR,
        layout = failrag_ipc::verdict::VERDICT_LAYOUT_VERSION,
        schema = failrag_ipc::verdict::VERDICT_SCHEMA_VERSION,
        frame = failrag_ipc::frame::FRAME_LAYOUT_VERSION,
        compositor = failrag_method::compose::COMPOSITOR_VERSION,
    )
}
