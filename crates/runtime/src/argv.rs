//! Command lines built from the tools' own typed argument structs.
//!
//! The pipeline (`md4all pipeline FILE`) runs `md4all-data`, `forkgan` and `md4all-depth` as
//! child processes. Rather than spelling their flags as strings, it fills in the tool's clap
//! argument struct (`md4all_forkgan::cli::TrainArgs`, …) and [`to_argv`] turns it into the
//! command line: each field's flag comes from the struct's own clap definition, its value from
//! its `serde` form. A field renamed in a tool no longer compiles in the pipeline; a flag renamed
//! is followed; and [`parse`] reads a line back through the same definition, which is how the
//! pipeline's tests check that every stage's line means what the pipeline meant.
//!
//! A value's serde form must be the string its clap parser reads: enums use `kebab-case` (clap's
//! `ValueEnum` names), other types serialize through `Display` ([`serialize_as_display!`]).
use anyhow::{bail, Context};
use clap::{ArgAction, Args, Command, FromArgMatches};
use serde::Serialize;
use serde_json::Value;

/// Parses `argv` (flags only, no program or subcommand name) into the argument struct `A`.
pub fn parse<A: Args + FromArgMatches>(argv: &[String]) -> anyhow::Result<A> {
    let cmd = A::augment_args(Command::new("args").no_binary_name(true));
    let matches = cmd.try_get_matches_from(argv).map_err(|e| anyhow::anyhow!("{}", e.render()))?;
    Ok(A::from_arg_matches(&matches)?)
}

/// The command line that [`parse`] reads back into `args`. Every value is spelled out, defaults
/// included (`None`, `false` and empty lists are left out), so the line means the same to a
/// tool built from other sources, e.g. another version found on `PATH`.
pub fn to_argv<A: Args + Serialize>(args: &A) -> anyhow::Result<Vec<String>> {
    let cmd = A::augment_args(Command::new("args"));
    let Value::Object(mut fields) = serde_json::to_value(args).context("serializing arguments")? else {
        bail!("arguments must serialize to a map of fields");
    };
    let mut flags = Vec::new();
    let mut positionals: Vec<(usize, Vec<String>)> = Vec::new();
    for arg in cmd.get_arguments() {
        let id = arg.get_id().as_str();
        let value = fields.remove(id).with_context(|| format!("field `{id}` is not serialized"))?;
        let words = words(&value).with_context(|| format!("field `{id}`"))?;
        if matches!(arg.get_action(), ArgAction::SetTrue) {
            if value == Value::Bool(true) {
                flags.push(long(arg)?);
            }
            continue;
        }
        if words.is_empty() {
            continue;
        }
        let delimiter = arg.get_value_delimiter();
        if arg.is_positional() {
            positionals.push((arg.get_index().unwrap_or(usize::MAX), words));
        } else if let Some(d) = delimiter {
            flags.extend([long(arg)?, words.join(&d.to_string())]);
        } else {
            for w in words {
                flags.extend([long(arg)?, w]);
            }
        }
    }
    if let Some(id) = fields.keys().next() {
        bail!("field `{id}` has no command-line argument");
    }
    positionals.sort_by_key(|(i, _)| *i);
    flags.extend(positionals.into_iter().flat_map(|(_, w)| w));
    Ok(flags)
}

/// The command line of a table of flags (`{"root": "/data", "keep_static": true, "conditions":
/// ["night"]}`) for the argument struct `A`: each key is a field of `A` (`-` and `_` alike) and
/// becomes its long flag, or its positional words; `true` is a bare switch and `false` is left
/// out; a list repeats the flag (or joins by its delimiter). A key that names no field becomes
/// `--key` all the same, so that `A`'s parser refuses it with its own message and suggestion.
pub fn table_argv<A: Args>(table: &serde_json::Map<String, Value>) -> anyhow::Result<Vec<String>> {
    let cmd = A::augment_args(Command::new("args"));
    let mut flags = Vec::new();
    let mut positionals = Vec::new();
    for (key, value) in table {
        let id = key.replace('-', "_");
        let arg = cmd.get_arguments().find(|a| a.get_id().as_str() == id);
        let words = words(value).with_context(|| format!("`{key}`"))?;
        let flag = match arg.and_then(|a| a.get_long()) {
            Some(l) => format!("--{l}"),
            None => format!("--{}", key.replace('_', "-")),
        };
        match (arg, value) {
            (Some(a), _) if a.is_positional() => positionals.extend(words),
            (_, Value::Bool(true)) => flags.push(flag),
            (_, Value::Bool(false)) => {}
            (Some(a), Value::Array(_)) if a.get_value_delimiter().is_some() => {
                let d = a.get_value_delimiter().expect("checked").to_string();
                flags.extend([flag, words.join(&d)]);
            }
            _ => {
                for w in words {
                    flags.extend([flag.clone(), w]);
                }
            }
        }
    }
    flags.extend(positionals);
    Ok(flags)
}

fn long(arg: &clap::Arg) -> anyhow::Result<String> {
    let l = arg.get_long().with_context(|| format!("argument `{}` has no long flag", arg.get_id()))?;
    Ok(format!("--{l}"))
}

/// The command-line words of one field's value: none for `None`, one per list element.
fn words(value: &Value) -> anyhow::Result<Vec<String>> {
    Ok(match value {
        Value::Null => vec![],
        Value::Bool(b) => vec![b.to_string()],
        Value::Number(n) => vec![n.to_string()],
        Value::String(s) => vec![s.clone()],
        Value::Array(items) => {
            let mut out = Vec::new();
            for v in items {
                match words(v)?.as_slice() {
                    [w] => out.push(w.clone()),
                    _ => bail!("a list element is not a single value: {v}"),
                }
            }
            out
        }
        Value::Object(_) => bail!("a nested map has no command-line form (flatten it)"),
    })
}

/// `impl Serialize` through `Display`, for values whose command-line form is their `Display`
/// (and whose `FromStr` reads it back).
#[macro_export]
macro_rules! serialize_as_display {
    ($t:ty) => {
        impl serde::Serialize for $t {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.collect_str(self)
            }
        }
    };
}

/// `impl Deserialize` through `FromStr`, for values a file spells as their command-line string.
#[macro_export]
macro_rules! deserialize_from_str {
    ($t:ty) => {
        impl<'de> serde::Deserialize<'de> for $t {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let s = String::deserialize(d)?;
                s.parse().map_err(serde::de::Error::custom)
            }
        }
    };
}

/// A sibling binary of the running one (`forkgan` beside `md4all`), else the one on `PATH`.
pub fn find_tool(name: &str) -> anyhow::Result<std::path::PathBuf> {
    let exe = std::env::current_exe().context("locating the running binary")?;
    let file = format!("{name}{}", std::env::consts::EXE_SUFFIX);
    let beside = exe.with_file_name(&file);
    if beside.is_file() {
        return Ok(beside);
    }
    let on_path = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .map(|d| d.join(&file))
        .find(|p| p.is_file());
    on_path.with_context(|| {
        format!(
            "`{name}` is neither beside {} nor on PATH: build the workspace (`cargo build --release`) \
             or install it (`cargo install --path crates/…`, see the README's install section)",
            exe.display()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[derive(Debug, PartialEq, Clone, Copy, serde::Serialize, clap::ValueEnum)]
    #[serde(rename_all = "kebab-case")]
    enum Mode {
        Raw,
        PpGt,
    }

    #[derive(Debug, PartialEq, clap::Args, serde::Serialize)]
    struct Inner {
        #[arg(long, default_value = "night")]
        domain: String,
    }

    #[derive(Debug, PartialEq, clap::Args, serde::Serialize)]
    struct Example {
        #[arg(long = "in")]
        input: PathBuf,
        #[arg(long)]
        steps: Option<u64>,
        #[arg(long)]
        resume: bool,
        #[arg(long)]
        translations: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "a,b")]
        conditions: Vec<String>,
        #[arg(long, value_enum, default_value = "raw")]
        mode: Mode,
        #[arg(long)]
        size: Option<crate::cli::Size>,
        #[command(flatten)]
        #[serde(flatten)]
        inner: Inner,
        reports: Vec<String>,
    }

    fn words(s: &[&str]) -> Vec<String> {
        s.iter().map(|w| w.to_string()).collect()
    }

    #[test]
    fn a_table_of_flags_becomes_the_struct_s_command_line() {
        let table = serde_json::json!({
            "input": "x", "steps": 3, "resume": true, "translations": ["t1", "t2"],
            "conditions": ["a", "c"], "mode": "pp-gt", "domain": "fog", "reports": ["r.json"],
        });
        let argv = table_argv::<Example>(table.as_object().unwrap()).unwrap();
        let e = parse::<Example>(&argv).unwrap();
        assert_eq!((e.input.to_str(), e.steps, e.resume), (Some("x"), Some(3), true));
        assert_eq!((e.translations, e.conditions), (words(&["t1", "t2"]), words(&["a", "c"])));
        assert_eq!((e.mode, e.inner.domain, e.reports), (Mode::PpGt, "fog".into(), words(&["r.json"])));
        // `false` is the switch left out; an unknown key reaches the parser, which names it.
        let table = serde_json::json!({"input": "x", "resume": false, "stepz": 3});
        let argv = table_argv::<Example>(table.as_object().unwrap()).unwrap();
        assert_eq!(argv, words(&["--in", "x", "--stepz", "3"]));
        let err = parse::<Example>(&argv).unwrap_err().to_string();
        assert!(err.contains("'--stepz'") && err.contains("'--steps'"), "{err}");
    }

    #[test]
    fn a_struct_becomes_its_command_line_and_parses_back() {
        let e = Example {
            input: "a b/c".into(),
            steps: Some(5),
            resume: true,
            translations: words(&["t1", "t2"]),
            conditions: words(&["a", "c"]),
            mode: Mode::PpGt,
            size: Some("64x192".parse().unwrap()),
            inner: Inner { domain: "fog".into() },
            reports: words(&["x=1.json", "y=2.json"]),
        };
        let argv = to_argv(&e).unwrap();
        assert_eq!(
            argv,
            words(&[
                "--in",
                "a b/c",
                "--steps",
                "5",
                "--resume",
                "--translations",
                "t1",
                "--translations",
                "t2",
                "--conditions",
                "a,c",
                "--mode",
                "pp-gt",
                "--size",
                "64x192",
                "--domain",
                "fog",
                "x=1.json",
                "y=2.json"
            ])
        );
        assert_eq!(parse::<Example>(&argv).unwrap(), e);
    }

    #[test]
    fn defaults_are_spelled_out_and_unset_values_left_out() {
        let e: Example = parse(&words(&["--in", "x"])).unwrap();
        assert_eq!(
            to_argv(&e).unwrap(),
            words(&["--in", "x", "--conditions", "a,b", "--mode", "raw", "--domain", "night"])
        );
    }

    #[test]
    fn a_flag_the_struct_lacks_is_refused_by_parse() {
        let e = parse::<Example>(&words(&["--in", "x", "--max-steps", "3"])).unwrap_err().to_string();
        assert!(e.contains("--max-steps"), "{e}");
    }

    #[test]
    fn a_field_without_an_argument_is_an_error() {
        #[derive(clap::Args, serde::Serialize)]
        struct Odd {
            #[arg(long)]
            a: u32,
            #[arg(skip)]
            hidden: u32,
        }
        let e = to_argv(&Odd { a: 1, hidden: 2 }).unwrap_err().to_string();
        assert!(e.contains("`hidden` has no command-line argument"), "{e}");
    }
}
