//! Closed sets of named values: a command-line choice, a field of a file. Each type lists
//! its values once ([`Named::ALL`]) and names each ([`Named::name`]); parsing, the
//! choices `--help` shows and the error for an unknown name all follow from that (the
//! command-line side is `liploc_cli::one_of`). Ours rather than strum's or clap's
//! `ValueEnum`: the same names serve files and flags, and the library crates stay free of
//! clap.

/// A type whose values form a closed set, each with one name.
pub trait Named: Sized + Copy + PartialEq + Send + Sync + 'static {
    /// What a value is called in messages ("loss", "similarity").
    const WHAT: &'static str;
    /// Every value, in the order `--help` lists them.
    const ALL: &'static [Self];
    /// The value's name on the command line and in files.
    fn name(self) -> &'static str;
    /// One line for `--help` beside the name: what the value is.
    fn help(self) -> &'static str;
}

/// [`Named`] (and `FromStr` through [`parse_named`]) for an enum of unit variants, each
/// with its name and its line of help (a value without one does not compile, so every
/// `Possible values:` line of `--help` says what the value is):
///
/// ```
/// #[derive(Debug, Clone, Copy, PartialEq)]
/// enum Light { Morning, Evening }
/// liploc_core::named!(Light, "light", Morning => "morning": "sun in the east", Evening => "evening": "sun in the west");
/// assert_eq!("evening".parse::<Light>(), Ok(Light::Evening));
/// ```
///
/// A variant left out is a compile error (the matches are exhaustive), so `ALL` is complete.
#[macro_export]
macro_rules! named {
    ($ty:ident, $what:literal, $($variant:ident => $name:literal: $help:literal),+ $(,)?) => {
        impl $crate::names::Named for $ty {
            const WHAT: &'static str = $what;
            const ALL: &'static [Self] = &[$($ty::$variant),+];
            fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
            fn help(self) -> &'static str {
                match self {
                    $($ty::$variant => $help),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                $crate::names::parse_named(s)
            }
        }
    };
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

    crate::named!(Fruit, "fruit", Apple => "apple": "an apple", Pear => "pear": "a pear");

    #[test]
    fn names_parse_and_unknown_names_are_listed() {
        assert_eq!(parse_named::<Fruit>("pear"), Ok(Fruit::Pear));
        assert_eq!(
            parse_named::<Fruit>("plum"),
            Err("unknown fruit 'plum' (apple, pear)".to_string())
        );
        assert_names_round_trip::<Fruit>();
        assert_eq!(
            (Fruit::Apple.help(), Fruit::Pear.help()),
            ("an apple", "a pear")
        );
    }

    #[derive(Debug, Clone, Copy, PartialEq)]
    struct Shared(u8);

    impl Named for Shared {
        const WHAT: &'static str = "shared";
        const ALL: &'static [Self] = &[Shared(1), Shared(2)];
        fn name(self) -> &'static str {
            "same"
        }
        fn help(self) -> &'static str {
            "two values, one name"
        }
    }

    #[test]
    #[should_panic]
    fn two_values_of_one_name_fail_the_check() {
        assert_names_round_trip::<Shared>();
    }
}
