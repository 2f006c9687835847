//! The documented TOML that `cpl-learner default-config` prints: the
//! config with each setting's doc comment (its first sentence) above it,
//! read from the schema's own source so there is no second copy.

use super::TrainConfig;

/// The config's sources, read for their doc comments so `default-config`
/// prints each setting with its documentation without a second copy of it:
/// the schema beside this file, and the network configs' sources, which
/// the common crate exports.
const SOURCES: [&str; 3] =
    [include_str!("schema.rs"), cpl_common::nets::CONFIG_SOURCES[0], cpl_common::nets::CONFIG_SOURCES[1]];

/// `(struct, field) -> its doc comment's first sentence`, for every
/// documented `pub` field of a `pub struct` in [`SOURCES`].
fn field_docs() -> std::collections::HashMap<(String, String), String> {
    let mut docs = std::collections::HashMap::new();
    for src in SOURCES {
        let (mut current, mut doc) = (None::<String>, Vec::<String>::new());
        for line in src.lines() {
            let t = line.trim();
            if let Some(name) = line.strip_prefix("pub struct ").and_then(|r| r.strip_suffix(" {")) {
                current = Some(name.to_string());
            } else if line == "}" {
                current = None;
            } else if let Some(d) = t.strip_prefix("///") {
                doc.push(d.trim().to_string());
                continue;
            } else if let (Some(s), Some(field)) = (&current, t.strip_prefix("pub ").and_then(|r| r.split_once(':')))
                && !doc.is_empty()
            {
                let text = doc.join(" ");
                // The first sentence: up to ". " (not inside "e.g. ").
                let first = text.match_indices(". ").map(|(i, _)| i).find(|&i| !text[..i].ends_with("e.g"));
                let first = first.map_or(text.as_str(), |i| &text[..=i]);
                docs.insert((s.clone(), field.0.trim().to_string()), first.trim_end_matches('.').to_string() + ".");
            }
            if !t.starts_with("#[") {
                doc.clear();
            }
        }
    }
    docs
}

impl TrainConfig {
    /// The config as TOML with each setting's doc comment above it (what
    /// `cpl-learner default-config` prints).
    pub fn to_documented_toml(&self) -> Result<String, toml::ser::Error> {
        let docs = field_docs();
        // Section name -> its struct, from TrainConfig's own fields.
        let section_type: std::collections::HashMap<String, String> = SOURCES[0]
            .split("pub struct TrainConfig {")
            .nth(1)
            .and_then(|rest| rest.split("\n}").next())
            .into_iter()
            .flat_map(|body| body.lines())
            .filter_map(|l| l.trim().strip_prefix("pub ")?.split_once(':'))
            .map(|(f, t)| (f.trim().to_string(), t.trim().trim_end_matches(',').to_string()))
            .collect();
        let mut out = String::new();
        let mut section: Option<&String> = None;
        let text = toml::to_string(self)?;
        for line in text.lines() {
            let t = line.trim();
            if let Some(name) = t.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
                // `[[model.layers]]` entries are not documented field by field.
                section = section_type.get(name).filter(|_| !name.starts_with('['));
            } else if let (Some(ty), Some((key, _))) = (section, t.split_once(" = "))
                && let Some(doc) = docs.get(&(ty.clone(), key.to_string()))
            {
                out.push_str("# ");
                out.push_str(doc);
                out.push('\n');
            }
            out.push_str(line);
            out.push('\n');
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_default_config_has_a_comment_on_every_setting_and_parses_back() {
        let text = TrainConfig::default().to_documented_toml().unwrap();
        let mut in_table = false;
        let mut previous = "";
        for line in text.lines() {
            if line.starts_with('[') {
                in_table = !line.starts_with("[[");
            } else if in_table && !line.starts_with('#') && line.contains(" = ") {
                assert!(previous.starts_with("# "), "no doc comment above `{line}`:\n{text}");
            }
            previous = line;
        }
        assert!(text.contains("# Side of the square training worlds (paper: 20).\nsize = 20"), "{text}");
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, TrainConfig::default());
    }
}
