//! The process-level tests, one binary: the real bridge and agent processes over real iceoryx2 shared memory, the
//! CLI tools, the VLM stage against the Ollama emulator, video sources through ffmpeg, the verdict clients, and the
//! deployment files. Helpers are in `failrag_tests` (tests/src/lib.rs).

mod admin;
mod cli_help;
mod clients;
mod end_to_end;
mod hot_reload;
mod index_cli;
mod llama_server;
mod malformed_frames;
mod metrics;
mod model_fetch;
mod mqtt;
mod opcua;
mod open_set;
mod region;
mod review_page;
mod systemd;
mod teach;
mod video_sources;
mod vlm;
