//! `klguard run --truth-cmd 'COMMAND ...'`: a truth simulator of the user's in place
//! of klguard-truth, started, relayed and judged by the launcher exactly as its own
//! (role truth: the same liveness watch by the monitor, the same exit-status rules).
//!
//! The command line is split into words as a POSIX shell would split it (quotes and
//! backslashes, by `shlex`), and the first word is the program (looked up on `PATH`
//! unless it contains a `/`). No shell runs it, on purpose: the launcher's signals
//! reach the simulator itself (a shell in between would be killed and leave it
//! running), its exit status is the simulator's own, and no word is re-split or
//! globbed behind the user's back. Who wants a pipeline can run one:
//! `--truth-cmd 'sh -c "..."'`.
//!
//! The run's identity and paths reach the simulator in its environment, and are
//! substituted into its words wherever they are named as `$NAME` or `${NAME}`:
//! [`RUN_ID`], [`RUN_TOKEN`], [`SCENARIO`], [`OUT`] (the paths absolute). `$$` is a
//! literal `$`; any other `$NAME` is refused, since no shell would expand it.

use std::path::{Path, PathBuf};

use klguard_ipc::launch::ChildSpec;
use klguard_ipc::Role;

/// The run id.
pub const RUN_ID: &str = "KLGUARD_RUN_ID";
/// The run token, 16 hex digits (the plan carries it too).
pub const RUN_TOKEN: &str = "KLGUARD_RUN_TOKEN";
/// The scenario file, absolute.
pub const SCENARIO: &str = "KLGUARD_SCENARIO";
/// The run's output directory, absolute.
pub const OUT: &str = "KLGUARD_OUT";

/// Every variable the launcher gives the command.
pub const VARIABLES: [&str; 4] = [RUN_ID, RUN_TOKEN, SCENARIO, OUT];

/// The name the launcher gives the simulator in its log and its verdict.
pub const NAME: &str = "truth-cmd";

/// A `--truth-cmd` as given: its words before substitution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TruthCommand {
    text: String,
    words: Vec<String>,
}

/// The values of [`VARIABLES`] for one run.
#[derive(Debug, Clone)]
pub struct Values {
    pub run_id: String,
    pub run_token: String,
    pub scenario: PathBuf,
    pub out: PathBuf,
}

impl Values {
    fn get(&self, name: &str) -> Option<String> {
        let path = |p: &Path| p.display().to_string();
        match name {
            RUN_ID => Some(self.run_id.clone()),
            RUN_TOKEN => Some(self.run_token.clone()),
            SCENARIO => Some(path(&self.scenario)),
            OUT => Some(path(&self.out)),
            _ => None,
        }
    }

    fn pairs(&self) -> Vec<(String, String)> {
        VARIABLES
            .iter()
            .map(|v| (v.to_string(), self.get(v).unwrap_or_default()))
            .collect()
    }
}

/// One word with `$NAME`, `${NAME}` and `$$` replaced; `lookup` gives a variable's
/// value (None: not one of ours).
fn substitute(word: &str, lookup: &dyn Fn(&str) -> Option<String>) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = word;
    while let Some(at) = rest.find('$') {
        out.push_str(&rest[..at]);
        let after = &rest[at + 1..];
        let is_name = |c: char| c.is_ascii_alphanumeric() || c == '_';
        let (name, tail) = if let Some(t) = after.strip_prefix('$') {
            out.push('$');
            rest = t;
            continue;
        } else if let Some(braced) = after.strip_prefix('{') {
            let end = braced
                .find('}')
                .ok_or_else(|| format!("`${{` without its `}}` in `{word}`"))?;
            (&braced[..end], &braced[end + 1..])
        } else {
            let end = after.find(|c: char| !is_name(c)).unwrap_or(after.len());
            (&after[..end], &after[end..])
        };
        if name.is_empty() {
            return Err(format!(
                "a `$` without a variable name in `{word}` (write `$$` for a literal `$`)"
            ));
        }
        let value = lookup(name).ok_or_else(|| {
            format!(
                "`${name}` is not one of the launcher's variables ({}); no shell expands \
                 the command, so other variables are not available (write `$$` for a \
                 literal `$`)",
                VARIABLES.join(", ")
            )
        })?;
        out.push_str(&value);
        rest = tail;
    }
    out.push_str(rest);
    Ok(out)
}

impl TruthCommand {
    /// Split and check a `--truth-cmd` (a command-line value parser).
    pub fn parse(text: &str) -> Result<Self, String> {
        let words = shlex::split(text).ok_or_else(|| {
            format!("`{text}` is not a command line (an unterminated quote or a trailing `\\`)")
        })?;
        if words.is_empty() {
            return Err("an empty command: give the program to start and its arguments".into());
        }
        // Every variable it names must be one of ours (a typo fails here, before anything
        // is started).
        let known = |n: &str| VARIABLES.contains(&n).then(String::new);
        for w in &words {
            substitute(w, &known)?;
        }
        Ok(TruthCommand {
            text: text.to_string(),
            words,
        })
    }

    /// The command as given.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// The words with the run's values substituted.
    pub fn words(&self, values: &Values) -> Result<Vec<String>, String> {
        let lookup = |n: &str| values.get(n);
        self.words.iter().map(|w| substitute(w, &lookup)).collect()
    }

    /// The child the launcher starts for this run: the program found, its arguments,
    /// the variables in its environment.
    pub fn child(&self, values: &Values) -> Result<ChildSpec, String> {
        let words = self.words(values)?;
        let program = which::which(&words[0]).map_err(|e| {
            let where_ = if words[0].contains('/') {
                "is not an executable file".to_string()
            } else {
                "was not found on PATH".to_string()
            };
            format!("cannot run `{}`: it {where_} ({e})", words[0])
        })?;
        Ok(ChildSpec {
            name: NAME,
            role: Role::Truth,
            program,
            args: words[1..].to_vec(),
            env: values.pairs(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values() -> Values {
        Values {
            run_id: "paper-1-2".into(),
            run_token: "00000000000000ab".into(),
            scenario: "/s/paper.toml".into(),
            out: "/o/run dir".into(),
        }
    }

    #[test]
    fn words_are_split_like_a_shell_and_variables_substituted() {
        let c = TruthCommand::parse(
            "python3 'my sim.py' --run-id $KLGUARD_RUN_ID --token=${KLGUARD_RUN_TOKEN} \
             --out \"$KLGUARD_OUT/x\" --price '$$5' $KLGUARD_SCENARIO",
        )
        .unwrap();
        assert_eq!(
            c.words(&values()).unwrap(),
            [
                "python3",
                "my sim.py",
                "--run-id",
                "paper-1-2",
                "--token=00000000000000ab",
                "--out",
                "/o/run dir/x",
                "--price",
                "$5",
                "/s/paper.toml"
            ]
        );
    }

    #[test]
    fn bad_command_lines_are_refused_with_the_reason() {
        for (text, wanted) in [
            ("", "an empty command"),
            ("   ", "an empty command"),
            ("sim 'unterminated", "unterminated quote"),
            (
                "sim --id $KLGUARD_RUN",
                "`$KLGUARD_RUN` is not one of the launcher's",
            ),
            ("sim $HOME/x", "`$HOME` is not one of"),
            ("sim ${KLGUARD_OUT", "without its `}`"),
            ("sim a$", "a `$` without a variable name"),
        ] {
            let e = TruthCommand::parse(text).unwrap_err();
            assert!(e.contains(wanted), "{text:?}: {e}");
        }
    }

    /// The program is found on PATH or as a path; the child is a truth with the four
    /// variables in its environment.
    #[test]
    fn the_child_is_the_program_found_with_the_variables() {
        let c = TruthCommand::parse("sh -c 'exit 0' $KLGUARD_RUN_ID").unwrap();
        let spec = c.child(&values()).unwrap();
        assert!(spec.program.is_absolute() && spec.program.ends_with("sh"));
        assert_eq!(spec.args, ["-c", "exit 0", "paper-1-2"]);
        assert_eq!(spec.role, Role::Truth);
        assert_eq!(spec.name, NAME);
        let env: Vec<&str> = spec.env.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(env, VARIABLES);
        assert_eq!(spec.env[3].1, "/o/run dir");
        let missing = TruthCommand::parse("no-such-program-klguard x").unwrap();
        let e = missing.child(&values()).unwrap_err();
        assert!(
            e.contains("`no-such-program-klguard`: it was not found on PATH"),
            "{e}"
        );
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("sim.py");
        std::fs::write(&plain, "not executable").unwrap();
        let c = TruthCommand::parse(&format!("'{}'", plain.display())).unwrap();
        let e = c.child(&values()).unwrap_err();
        assert!(e.contains("is not an executable file"), "{e}");
    }
}
