//! The subset of Python's pickle virtual machine that `torch.save` output needs.
//!
//! Nothing is ever imported or called: `GLOBAL` yields a name, and `REDUCE` builds a
//! tensor only for the few torch rebuild functions that state dicts use; any other call
//! stays an inert [`Value::Call`] so a foreign object can be reported, not executed.

use std::collections::HashMap;

/// Element type of a torch storage, from its class name (`torch.FloatStorage`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    pub fn from_storage_class(name: &str) -> Option<Self> {
        Some(match name {
            "DoubleStorage" => Self::F64,
            "FloatStorage" => Self::F32,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, Self::F64 | Self::F32 | Self::F16 | Self::BF16)
    }
}

/// A storage named by a persistent id: its bytes are the archive entry `data/<key>`.
#[derive(Debug, Clone, PartialEq)]
pub struct StorageRef {
    pub dtype: DType,
    pub key: String,
    pub numel: usize,
}

/// A strided view into a storage (`torch._utils._rebuild_tensor_v2`).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    pub storage: StorageRef,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion order kept, as in `OrderedDict`.
    Dict(Vec<(Value, Value)>),
    /// `module.name`, never resolved.
    Global(String, String),
    Storage(StorageRef),
    Tensor(TensorRef),
    /// A call the reader does not perform: callable and its arguments.
    Call(Box<Value>, Box<Value>),
}

impl Value {
    pub fn describe(&self) -> String {
        match self {
            Value::Global(m, n) => format!("{m}.{n}"),
            Value::Call(f, _) => format!("an object made by {}", f.describe()),
            Value::Dict(_) => "dict".into(),
            Value::Tuple(_) => "tuple".into(),
            Value::List(_) => "list".into(),
            Value::Str(s) => format!("'{s}'"),
            Value::Tensor(_) => "tensor".into(),
            other => format!("{other:?}"),
        }
    }
}

enum Slot {
    Mark,
    Value(Value),
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Slot>,
    memo: HashMap<u32, Value>,
}

type Result<T> = std::result::Result<T, String>;

/// Run a pickle stream to its STOP and return the object it builds.
pub fn unpickle(data: &[u8]) -> Result<Value> {
    let mut m = Machine {
        data,
        pos: 0,
        stack: Vec::new(),
        memo: HashMap::new(),
    };
    loop {
        let at = m.pos;
        let op = m.take(1)?[0];
        if op == b'.' {
            return m.pop().map_err(|e| format!("at STOP: {e}"));
        }
        m.step(op)
            .map_err(|e| format!("pickle opcode 0x{op:02x} at byte {at}: {e}"))?;
    }
}

impl Machine<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(format!(
                "pickle stream truncated at byte {} (wanted {n} more)",
                self.pos
            ));
        };
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().expect("2")))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }
    fn line(&mut self) -> Result<String> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("unterminated line")?;
        let s = String::from_utf8(rest[..n].to_vec()).map_err(|_| "line is not UTF-8")?;
        self.pos += n + 1;
        Ok(s)
    }
    fn string(&mut self, n: usize) -> Result<String> {
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| "string is not UTF-8".into())
    }

    fn push(&mut self, v: Value) {
        self.stack.push(Slot::Value(v));
    }
    fn pop(&mut self) -> Result<Value> {
        match self.stack.pop() {
            Some(Slot::Value(v)) => Ok(v),
            Some(Slot::Mark) => Err("unexpected MARK on the stack".into()),
            None => Err("stack underflow".into()),
        }
    }
    fn top(&mut self) -> Result<&mut Value> {
        match self.stack.last_mut() {
            Some(Slot::Value(v)) => Ok(v),
            _ => Err("no object on the stack".into()),
        }
    }
    /// Everything above the topmost MARK, which is removed.
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let at = self
            .stack
            .iter()
            .rposition(|s| matches!(s, Slot::Mark))
            .ok_or("no MARK on the stack")?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items
            .into_iter()
            .map(|s| match s {
                Slot::Value(v) => v,
                Slot::Mark => unreachable!("topmost mark"),
            })
            .collect())
    }
    fn memo_put(&mut self, key: u32) -> Result<()> {
        let v = self.top()?.clone();
        self.memo.insert(key, v);
        Ok(())
    }
    fn memo_get(&mut self, key: u32) -> Result<()> {
        let v = self
            .memo
            .get(&key)
            .cloned()
            .ok_or_else(|| format!("memo key {key} was never stored"))?;
        self.push(v);
        Ok(())
    }

    fn step(&mut self, op: u8) -> Result<()> {
        match op {
            0x80 => {
                let proto = self.u8()?;
                if proto > 5 {
                    return Err(format!("pickle protocol {proto} is newer than 5"));
                }
            }
            0x95 => {
                self.u64()?; // FRAME: a length hint only
            }
            b'(' => self.stack.push(Slot::Mark),
            b'}' => self.push(Value::Dict(Vec::new())),
            b']' => self.push(Value::List(Vec::new())),
            b')' => self.push(Value::Tuple(Vec::new())),
            b'N' => self.push(Value::None),
            0x88 => self.push(Value::Bool(true)),
            0x89 => self.push(Value::Bool(false)),
            b'K' => {
                let v = self.u8()?;
                self.push(Value::Int(v.into()))
            }
            b'M' => {
                let v = self.u16()?;
                self.push(Value::Int(v.into()))
            }
            b'J' => {
                let v = self.u32()? as i32;
                self.push(Value::Int(v.into()))
            }
            0x8a => {
                let n = self.u8()? as usize;
                let bytes = self.take(n)?;
                if n > 8 {
                    return Err(format!("integer of {n} bytes does not fit 64 bits"));
                }
                let mut buf = [0u8; 8];
                buf[..n].copy_from_slice(bytes);
                if n > 0 && bytes[n - 1] & 0x80 != 0 {
                    buf[n..].fill(0xff); // sign-extend
                }
                self.push(Value::Int(i64::from_le_bytes(buf)))
            }
            b'G' => {
                let v = f64::from_be_bytes(self.take(8)?.try_into().expect("8"));
                self.push(Value::Float(v))
            }
            b'X' => {
                let n = self.u32()? as usize;
                let s = self.string(n)?;
                self.push(Value::Str(s))
            }
            0x8c => {
                let n = self.u8()? as usize;
                let s = self.string(n)?;
                self.push(Value::Str(s))
            }
            0x8d => {
                let n = self.u64()? as usize;
                let s = self.string(n)?;
                self.push(Value::Str(s))
            }
            b'U' | b'C' => {
                let n = self.u8()? as usize;
                let b = self.take(n)?.to_vec();
                self.push(Value::Bytes(b))
            }
            b'T' | b'B' => {
                let n = self.u32()? as usize;
                let b = self.take(n)?.to_vec();
                self.push(Value::Bytes(b))
            }
            b'q' => {
                let k = self.u8()?;
                self.memo_put(k.into())?
            }
            b'r' => {
                let k = self.u32()?;
                self.memo_put(k)?
            }
            0x94 => {
                let k = self.memo.len() as u32;
                self.memo_put(k)?
            }
            b'h' => {
                let k = self.u8()?;
                self.memo_get(k.into())?
            }
            b'j' => {
                let k = self.u32()?;
                self.memo_get(k)?
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.push(Value::Global(module, name))
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => self.push(Value::Global(m, n)),
                    _ => return Err("STACK_GLOBAL wants two strings".into()),
                }
            }
            b't' => {
                let items = self.pop_mark()?;
                self.push(Value::Tuple(items))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop()?);
                }
                items.reverse();
                self.push(Value::Tuple(items))
            }
            b'a' => {
                let v = self.pop()?;
                match self.top()? {
                    Value::List(l) => l.push(v),
                    other => return Err(format!("APPEND to {}", other.describe())),
                }
            }
            b'e' => {
                let items = self.pop_mark()?;
                match self.top()? {
                    Value::List(l) => l.extend(items),
                    other => return Err(format!("APPENDS to {}", other.describe())),
                }
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                match self.top()? {
                    Value::Dict(d) => d.push((k, v)),
                    other => return Err(format!("SETITEM on {}", other.describe())),
                }
            }
            b'u' => {
                let items = self.pop_mark()?;
                if !items.len().is_multiple_of(2) {
                    return Err("SETITEMS with an odd number of items".into());
                }
                let mut it = items.into_iter();
                let mut pairs = Vec::new();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    pairs.push((k, v));
                }
                match self.top()? {
                    Value::Dict(d) => d.extend(pairs),
                    other => return Err(format!("SETITEMS on {}", other.describe())),
                }
            }
            b'Q' => {
                let pid = self.pop()?;
                let storage = persistent_storage(pid)?;
                self.push(Value::Storage(storage))
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let v = reduce(callable, args)?;
                self.push(v)
            }
            b'b' => {
                // BUILD sets attributes (an OrderedDict's `_metadata`): not needed to
                // read tensors, so the state is dropped.
                self.pop()?;
                self.top()?;
            }
            b'0' => {
                self.pop()?;
            }
            b'2' => {
                let v = self.top()?.clone();
                self.push(v)
            }
            _ => return Err("opcode not used by torch.save (or not a pickle)".into()),
        }
        Ok(())
    }
}

/// torch's persistent id: `('storage', <StorageClass>, key, location, numel)`.
fn persistent_storage(pid: Value) -> Result<StorageRef> {
    let Value::Tuple(items) = pid else {
        return Err(format!("persistent id is {}, not a tuple", pid.describe()));
    };
    match items.as_slice() {
        [Value::Str(kind), Value::Global(_, class), Value::Str(key), _location, Value::Int(numel)]
            if kind == "storage" =>
        {
            let dtype = DType::from_storage_class(class)
                .ok_or_else(|| format!("storage class {class} is not supported"))?;
            Ok(StorageRef {
                dtype,
                key: key.clone(),
                numel: usize::try_from(*numel).map_err(|_| "negative storage size")?,
            })
        }
        _ => Err(format!(
            "persistent id {items:?} is not a torch storage reference"
        )),
    }
}

fn usizes(v: &Value, what: &str) -> Result<Vec<usize>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|x| match x {
                Value::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err(format!("{what} holds {}", x.describe())),
            })
            .collect(),
        _ => Err(format!("{what} is {}", v.describe())),
    }
}

fn reduce(callable: Value, args: Value) -> Result<Value> {
    let Value::Global(module, name) = &callable else {
        return Ok(Value::Call(Box::new(callable), Box::new(args)));
    };
    let argv = match &args {
        Value::Tuple(a) => a.as_slice(),
        _ => &[],
    };
    match (module.as_str(), name.as_str()) {
        ("collections", "OrderedDict") if argv.is_empty() => Ok(Value::Dict(Vec::new())),
        ("torch._utils", "_rebuild_tensor" | "_rebuild_tensor_v2") => match argv {
            [Value::Storage(s), Value::Int(offset), size, stride, ..] => {
                let shape = usizes(size, "tensor size")?;
                let stride = usizes(stride, "tensor stride")?;
                if shape.len() != stride.len() {
                    return Err(format!(
                        "tensor size {shape:?} and stride {stride:?} differ in rank"
                    ));
                }
                Ok(Value::Tensor(TensorRef {
                    storage: s.clone(),
                    offset: usize::try_from(*offset).map_err(|_| "negative storage offset")?,
                    shape,
                    stride,
                }))
            }
            _ => Err(format!("{module}.{name} with unexpected arguments")),
        },
        ("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state") => {
            match argv.first() {
                Some(t @ Value::Tensor(_)) => Ok(t.clone()),
                _ => Err(format!("{module}.{name} without a tensor")),
            }
        }
        _ => Ok(Value::Call(Box::new(callable), Box::new(args))),
    }
}
