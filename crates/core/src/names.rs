//! Closed sets of named values: a command-line choice, a field of a file. Each type lists
//! its values once ([`Named::ALL`]) and names each ([`Named::name`]); parsing, the
//! choices `--help` shows and the error for an unknown name all follow from that (the
//! command-line side is `liploc_cli::one_of`).

/// A type whose values form a closed set, each with one name.
pub trait Named: Sized + Copy + PartialEq + Send + Sync + 'static {
    /// What a value is called in messages ("loss", "similarity").
    const WHAT: &'static str;
    /// Every value, in the order `--help` lists them.
    const ALL: &'static [Self];
    /// The value's name on the command line and in files.
    fn name(self) -> &'static str;
    /// One line for `--help` beside the name (none by default).
    fn help(self) -> &'static str {
        ""
    }
}

/// The value named `s`, or an error that lists the names.
pub fn parse_named<T: Named>(s: &str) -> Result<T, String> {
    T::ALL
        .iter()
        .copied()
        .find(|v| v.name() == s)
        .ok_or_else(|| {
            let names: Vec<_> = T::ALL.iter().map(|v| v.name()).collect();
            format!("unknown {} '{s}' ({})", T::WHAT, names.join(", "))
        })
}

/// Every name of T parses back to its value and no two values share one: the check each
/// type's tests run.
pub fn assert_names_round_trip<T: Named + std::fmt::Debug>() {
    for (i, v) in T::ALL.iter().enumerate() {
        assert_eq!(parse_named::<T>(v.name()), Ok(*v), "{}", T::WHAT);
        assert!(
            T::ALL[..i].iter().all(|u| u.name() != v.name() && u != v),
            "{} '{}' listed twice",
            T::WHAT,
            v.name()
        );
    }
    assert!(parse_named::<T>("no-such-name").is_err());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Fruit {
        Apple,
        Pear,
    }

    impl Named for Fruit {
        const WHAT: &'static str = "fruit";
        const ALL: &'static [Self] = &[Fruit::Apple, Fruit::Pear];
        fn name(self) -> &'static str {
            match self {
                Fruit::Apple => "apple",
                Fruit::Pear => "pear",
            }
        }
    }

    #[test]
    fn names_parse_and_unknown_names_are_listed() {
        assert_eq!(parse_named::<Fruit>("pear"), Ok(Fruit::Pear));
        assert_eq!(
            parse_named::<Fruit>("plum"),
            Err("unknown fruit 'plum' (apple, pear)".to_string())
        );
        assert_names_round_trip::<Fruit>();
    }

    #[derive(Debug, Clone, Copy, PartialEq)]
    struct Shared(u8);

    impl Named for Shared {
        const WHAT: &'static str = "shared";
        const ALL: &'static [Self] = &[Shared(1), Shared(2)];
        fn name(self) -> &'static str {
            "same"
        }
    }

    #[test]
    #[should_panic]
    fn two_values_of_one_name_fail_the_check() {
        assert_names_round_trip::<Shared>();
    }
}
