//! Man pages and shell completions, generated from a binary's own clap definition so they cannot drift from
//! `--help`. Every binary calls [`write_if_asked`] first thing; the Debian package's build (deploy/deb/build.sh)
//! runs each with `FAILRAG_WRITE_CLI_DOCS=DIR`.

use std::path::Path;

/// The variable that asks a binary to write its docs into a folder and exit.
pub const WRITE_CLI_DOCS_ENV: &str = "FAILRAG_WRITE_CLI_DOCS";

/// When `FAILRAG_WRITE_CLI_DOCS=DIR` is set: writes `DIR/man/<bin>[-<sub>…].1` (a page per subcommand) and
/// `DIR/completions/{bash,zsh,fish}/…` for `command`, then exits (0, or 1 with the reason).
pub fn write_if_asked(command: impl FnOnce() -> clap::Command) {
    let Some(dir) = std::env::var_os(WRITE_CLI_DOCS_ENV) else { return };
    // The binary's own name: the verdict clients share a crate, whose name clap would take.
    let name =
        std::env::args_os().next().and_then(|a| Path::new(&a).file_name().map(|n| n.to_string_lossy().to_string()));
    let command = command();
    let command = match name {
        Some(n) => command.name(&*Box::leak(n.into_boxed_str())),
        None => command,
    };
    let code = match write(command, Path::new(&dir)) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("{WRITE_CLI_DOCS_ENV}: writing into {}: {e}", Path::new(&dir).display());
            1
        }
    };
    std::process::exit(code);
}

/// Writes the man pages and completions of `command` under `dir` (see [`write_if_asked`]).
pub fn write(command: clap::Command, dir: &Path) -> std::io::Result<()> {
    // No pages for clap's `help` pseudo-subcommands.
    fn without_help(command: clap::Command) -> clap::Command {
        command.disable_help_subcommand(true).mut_subcommands(without_help)
    }
    let mut command = without_help(command);
    command.build();
    let man = dir.join("man");
    std::fs::create_dir_all(&man)?;
    clap_mangen::generate_to(command.clone(), &man)?;
    let name = command.get_name().to_string();
    for (shell, sub) in
        [(clap_complete::Shell::Bash, "bash"), (clap_complete::Shell::Zsh, "zsh"), (clap_complete::Shell::Fish, "fish")]
    {
        let out = dir.join("completions").join(sub);
        std::fs::create_dir_all(&out)?;
        let written = clap_complete::generate_to(shell, &mut command, &name, &out)?;
        // bash-completion looks a command's file up by the command's own name.
        if shell == clap_complete::Shell::Bash {
            std::fs::rename(&written, out.join(&name))?;
        }
    }
    Ok(())
}
