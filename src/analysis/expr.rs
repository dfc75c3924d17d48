//! Read-out columns derived from the recorded state: `height=sin(3*position)`, `speed=abs(velocity)`.
//!
//! A small arithmetic language over the state's named columns: numbers, names, `+ - * / ^`,
//! parentheses, unary minus and the functions `sin cos tan exp ln sqrt abs atan2(y, x)`. Parsed
//! once into a tree, evaluated per sample.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
enum Node {
    Number(f64),
    /// A state column, by index.
    Column(usize),
    Neg(Box<Node>),
    Binary(char, Box<Node>, Box<Node>),
    Call(Function, Vec<Node>),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Function {
    Sin,
    Cos,
    Tan,
    Exp,
    Ln,
    Sqrt,
    Abs,
    Atan2,
}

impl Function {
    fn parse(name: &str) -> Option<(Self, usize)> {
        Some(match name {
            "sin" => (Self::Sin, 1),
            "cos" => (Self::Cos, 1),
            "tan" => (Self::Tan, 1),
            "exp" => (Self::Exp, 1),
            "ln" => (Self::Ln, 1),
            "sqrt" => (Self::Sqrt, 1),
            "abs" => (Self::Abs, 1),
            "atan2" => (Self::Atan2, 2),
            _ => return None,
        })
    }
}

/// A parse error: what was wrong and where (a character offset into the expression).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("'{expr}' at character {at}: {reason}")]
pub struct Error {
    pub expr: String,
    pub at: usize,
    pub reason: String,
}

/// A parsed expression over named state columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Expr {
    source: String,
    root: Node,
}

impl fmt::Display for Expr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.source)
    }
}

impl Expr {
    /// Parses `source`, resolving names against `columns` (the state's column names).
    pub fn parse(source: &str, columns: &[String]) -> Result<Self, Error> {
        let mut p = Parser {
            src: source,
            chars: source.char_indices().collect(),
            pos: 0,
            columns,
        };
        let root = p.sum()?;
        p.skip_space();
        if p.pos < p.chars.len() {
            return Err(p.error("unexpected input"));
        }
        Ok(Self {
            source: source.to_string(),
            root,
        })
    }

    /// The value on one state row (in the columns' order).
    pub fn eval(&self, state: &[f64]) -> f64 {
        eval(&self.root, state)
    }
}

fn eval(node: &Node, s: &[f64]) -> f64 {
    match node {
        Node::Number(v) => *v,
        Node::Column(i) => s[*i],
        Node::Neg(a) => -eval(a, s),
        Node::Binary(op, a, b) => {
            let (a, b) = (eval(a, s), eval(b, s));
            match op {
                '+' => a + b,
                '-' => a - b,
                '*' => a * b,
                '/' => a / b,
                _ => a.powf(b),
            }
        }
        Node::Call(f, args) => {
            let a = eval(&args[0], s);
            match f {
                Function::Sin => a.sin(),
                Function::Cos => a.cos(),
                Function::Tan => a.tan(),
                Function::Exp => a.exp(),
                Function::Ln => a.ln(),
                Function::Sqrt => a.sqrt(),
                Function::Abs => a.abs(),
                Function::Atan2 => a.atan2(eval(&args[1], s)),
            }
        }
    }
}

struct Parser<'a> {
    src: &'a str,
    chars: Vec<(usize, char)>,
    pos: usize,
    columns: &'a [String],
}

impl Parser<'_> {
    fn error(&self, reason: &str) -> Error {
        Error {
            expr: self.src.to_string(),
            at: self.pos,
            reason: reason.into(),
        }
    }

    fn skip_space(&mut self) {
        while self
            .chars
            .get(self.pos)
            .is_some_and(|c| c.1.is_whitespace())
        {
            self.pos += 1;
        }
    }

    fn peek(&mut self) -> Option<char> {
        self.skip_space();
        self.chars.get(self.pos).map(|c| c.1)
    }

    fn expect(&mut self, c: char) -> Result<(), Error> {
        if self.peek() == Some(c) {
            self.pos += 1;
            Ok(())
        } else {
            Err(self.error(&format!("expected '{c}'")))
        }
    }

    /// sum := product (('+' | '-') product)*
    fn sum(&mut self) -> Result<Node, Error> {
        let mut left = self.product()?;
        while let Some(op @ ('+' | '-')) = self.peek() {
            self.pos += 1;
            left = Node::Binary(op, Box::new(left), Box::new(self.product()?));
        }
        Ok(left)
    }

    /// product := unary (('*' | '/') unary)*
    fn product(&mut self) -> Result<Node, Error> {
        let mut left = self.unary()?;
        while let Some(op @ ('*' | '/')) = self.peek() {
            self.pos += 1;
            left = Node::Binary(op, Box::new(left), Box::new(self.unary()?));
        }
        Ok(left)
    }

    /// unary := '-' unary | power
    fn unary(&mut self) -> Result<Node, Error> {
        if self.peek() == Some('-') {
            self.pos += 1;
            return Ok(Node::Neg(Box::new(self.unary()?)));
        }
        self.power()
    }

    /// power := atom ('^' unary)?   (right-associative, binds tighter than unary minus on its left)
    fn power(&mut self) -> Result<Node, Error> {
        let base = self.atom()?;
        if self.peek() == Some('^') {
            self.pos += 1;
            return Ok(Node::Binary('^', Box::new(base), Box::new(self.unary()?)));
        }
        Ok(base)
    }

    fn atom(&mut self) -> Result<Node, Error> {
        match self.peek() {
            Some('(') => {
                self.pos += 1;
                let inner = self.sum()?;
                self.expect(')')?;
                Ok(inner)
            }
            Some(c) if c.is_ascii_digit() || c == '.' => {
                let start = self.pos;
                while self
                    .chars
                    .get(self.pos)
                    .is_some_and(|c| c.1.is_ascii_digit() || c.1 == '.' || c.1 == 'e' || c.1 == 'E')
                {
                    // An exponent's sign belongs to the number.
                    let was_e = matches!(self.chars[self.pos].1, 'e' | 'E');
                    self.pos += 1;
                    if was_e && matches!(self.chars.get(self.pos).map(|c| c.1), Some('+' | '-')) {
                        self.pos += 1;
                    }
                }
                let text: String = self.chars[start..self.pos].iter().map(|c| c.1).collect();
                text.parse().map(Node::Number).map_err(|_| Error {
                    at: start,
                    ..self.error(&format!("'{text}' is not a number"))
                })
            }
            Some(c) if c.is_ascii_alphabetic() || c == '_' => {
                let start = self.pos;
                while self
                    .chars
                    .get(self.pos)
                    .is_some_and(|c| c.1.is_ascii_alphanumeric() || "_.".contains(c.1))
                {
                    self.pos += 1;
                }
                let name: String = self.chars[start..self.pos].iter().map(|c| c.1).collect();
                if self.peek() == Some('(') {
                    let (f, arity) = Function::parse(&name).ok_or_else(|| Error {
                        at: start,
                        ..self.error(&format!(
                            "unknown function '{name}' (known: sin cos tan exp ln sqrt abs atan2)"
                        ))
                    })?;
                    self.pos += 1;
                    let mut args = vec![self.sum()?];
                    while self.peek() == Some(',') {
                        self.pos += 1;
                        args.push(self.sum()?);
                    }
                    self.expect(')')?;
                    if args.len() != arity {
                        return Err(Error {
                            at: start,
                            ..self.error(&format!(
                                "{name} takes {arity} argument(s), got {}",
                                args.len()
                            ))
                        });
                    }
                    return Ok(Node::Call(f, args));
                }
                match self.columns.iter().position(|c| *c == name) {
                    Some(i) => Ok(Node::Column(i)),
                    None => Err(Error {
                        at: start,
                        ..self.error(&format!(
                            "no state column '{name}' (the data has {})",
                            self.columns.join(", ")
                        ))
                    }),
                }
            }
            Some(c) => Err(self.error(&format!("unexpected '{c}'"))),
            None => Err(self.error("unexpected end")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cols() -> Vec<String> {
        vec!["position".into(), "velocity".into(), "theta".into()]
    }

    #[test]
    fn arithmetic_and_functions_evaluate_on_the_named_columns() {
        let s = [0.5, -0.02, 1.0];
        let cases = [
            ("sin(3*position)", (1.5f64).sin()),
            (
                "velocity^2/2 + 0.0025/3*sin(3*position)",
                2e-4 + 0.0025 / 3.0 * 1.5f64.sin(),
            ),
            ("-velocity", 0.02),
            ("-2^2", -4.0),
            ("2^-1", 0.5),
            ("atan2(sin(theta), cos(theta))", 1.0),
            ("abs(velocity) * 1e3", 20.0),
            ("1.5e-1 + (position - 1) * 2", 0.15 - 1.0),
        ];
        for (src, want) in cases {
            let got = Expr::parse(src, &cols()).unwrap().eval(&s);
            assert!((got - want).abs() < 1e-12, "{src}: {got} vs {want}");
        }
    }

    #[test]
    fn errors_say_what_and_where() {
        for (src, part) in [
            ("sin(height)", "no state column 'height'"),
            ("foo(position)", "unknown function 'foo'"),
            ("atan2(position)", "takes 2 argument"),
            ("position +", "unexpected end"),
            ("(position", "expected ')'"),
            ("position position", "unexpected input"),
            ("$position", "unexpected '$'"),
        ] {
            let err = Expr::parse(src, &cols()).unwrap_err();
            assert!(err.to_string().contains(part), "{src}: {err}");
        }
    }
}
