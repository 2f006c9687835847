//! How the binaries print an error: its message, then each cause in turn,
//! each said once.
//!
//! Many errors here put their cause in their own message (`cannot write
//! {path}: {source}`, so that `{}` alone says what happened) *and* expose
//! it as `source()`. Printing the chain naively (anyhow's `{:#}`) then says
//! the cause twice: "cannot write a: File exists (os error 17): File exists
//! (os error 17)". [`chain`] drops a cause whose text the message before it
//! already ends with.

use std::error::Error;

/// `error`'s message and its causes, joined by ": ", none said twice.
pub fn chain(error: &(dyn Error + 'static)) -> String {
    let mut out = error.to_string();
    let mut said = out.clone();
    let mut next = error.source();
    while let Some(cause) = next {
        let text = cause.to_string();
        if !said.ends_with(&text) && !text.is_empty() {
            out.push_str(": ");
            out.push_str(&text);
        }
        said = text;
        next = cause.source();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot write {path}: {source}")]
    struct Write {
        path: String,
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("saving the run")]
    struct Saving(#[source] Write);

    #[test]
    fn a_cause_inside_the_message_is_not_said_again_and_one_outside_it_is() {
        let io = || std::io::Error::from(std::io::ErrorKind::AlreadyExists);
        let inner = Write { path: "afile".into(), source: io() };
        let once = chain(&inner);
        assert_eq!(once.matches(&io().to_string()).count(), 1, "{once}");
        // A wrapper that does not repeat its cause gets it appended.
        let outer = chain(&Saving(Write { path: "afile".into(), source: io() }));
        assert_eq!(outer, format!("saving the run: cannot write afile: {}", io()));
    }
}
