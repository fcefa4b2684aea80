#include "tools/kernel_args/declaration.h"

#include <cctype>
#include <map>
#include <sstream>
#include <stdexcept>

namespace clg::kernel_args {
namespace {

// Value types and their host fields: the C++ type a call site fills in and
// how it becomes the kernel's bytes. `int` keeps KernelArg::i32's range
// check; `real` takes the precision of the build (pack's DType).
struct ValueType {
  const char* field;
  const char* pack;  // printf-style: %s is the field
};

const std::map<std::string, ValueType>& value_types() {
  static const std::map<std::string, ValueType> types = {
      {"int", {"int64_t", "KernelArg::i32(%s.value)"}},
      {"uint", {"cl_uint", "KernelArg::of(%s.value)"}},
      {"long", {"cl_long", "KernelArg::of(%s.value)"}},
      {"ulong", {"cl_ulong", "KernelArg::of(%s.value)"}},
      {"float", {"cl_float", "KernelArg::of(%s.value)"}},
      {"double", {"cl_double", "KernelArg::of(%s.value)"}},
      {"real", {"double", "KernelArg::real(%s.value, real_type)"}},
      {"int2", {"cl_int2", "KernelArg::of(%s.value)"}},
      {"int4", {"cl_int4", "KernelArg::of(%s.value)"}},
      {"int8", {"cl_int8", "KernelArg::of(%s.value)"}},
      {"int16", {"cl_int16", "KernelArg::of(%s.value)"}},
  };
  return types;
}

bool is_identifier(const std::string& s) {
  if (s.empty() || std::isdigit(static_cast<unsigned char>(s[0]))) return false;
  for (char ch : s)
    if (!std::isalnum(static_cast<unsigned char>(ch)) && ch != '_') return false;
  return true;
}

std::vector<std::string> words(const std::string& s) {
  std::istringstream is(s);
  std::vector<std::string> out;
  for (std::string w; is >> w;) out.push_back(w);
  return out;
}

std::string strip_comments(const std::string& text) {
  std::string out;
  bool comment = false;
  for (char ch : text) {
    if (ch == '#') comment = true;
    if (ch == '\n') comment = false;
    out += comment ? ' ' : ch;
  }
  return out;
}

class Parser {
 public:
  Parser(const std::string& text, const std::string& file) : text_(strip_comments(text)), file_(file) {}

  std::vector<Declaration> parse() {
    std::vector<Declaration> out;
    for (skip_space(); pos_ < text_.size(); skip_space()) out.push_back(declaration());
    return out;
  }

 private:
  [[noreturn]] void fail(int line, const std::string& what) const {
    throw std::runtime_error(file_ + ":" + std::to_string(line) + ": " + what);
  }

  void skip_space() {
    while (pos_ < text_.size() && std::isspace(static_cast<unsigned char>(text_[pos_]))) advance();
  }
  void advance() {
    if (text_[pos_++] == '\n') ++line_;
  }

  Declaration declaration() {
    Declaration d;
    d.line = line_;
    const size_t open = text_.find('(', pos_);
    if (open == std::string::npos) fail(line_, "expected `name(parameters)`");
    d.name = text_.substr(pos_, open - pos_);
    while (!d.name.empty() && std::isspace(static_cast<unsigned char>(d.name.back()))) d.name.pop_back();
    if (!is_identifier(d.name)) fail(line_, "`" + d.name + "` is no kernel name");
    while (pos_ <= open) advance();
    const size_t close = text_.find(')', pos_);
    if (close == std::string::npos) fail(d.line, d.name + ": no closing parenthesis");
    const std::string list = text_.substr(pos_, close - pos_);
    if (list.find('(') != std::string::npos) fail(d.line, d.name + ": no closing parenthesis before the next `(`");
    d.params = params(list, d);
    while (pos_ <= close) advance();
    skip_space();
    if (text_.compare(pos_, 3, "for") == 0 &&
        (pos_ + 3 == text_.size() || std::isspace(static_cast<unsigned char>(text_[pos_ + 3])))) {
      const size_t eol = std::min(text_.find('\n', pos_), text_.size());
      d.kernels = kernels(text_.substr(pos_, eol - pos_), d);
      while (pos_ < eol) advance();
    } else {
      d.kernels = {d.name};
    }
    return d;
  }

  std::vector<std::string> kernels(const std::string& rest, const Declaration& d) const {
    std::vector<std::string> w = words(rest);
    if (w.size() < 2) fail(line_, d.name + ": `for` names no kernel");
    for (size_t i = 1; i < w.size(); ++i) {
      std::string stem = w[i].back() == '*' ? w[i].substr(0, w[i].size() - 1) : w[i];
      if (!is_identifier(stem)) fail(line_, d.name + ": `" + w[i] + "` is no kernel name or prefix*");
    }
    return {w.begin() + 1, w.end()};
  }

  std::vector<Param> params(const std::string& list, const Declaration& d) const {
    std::vector<Param> out;
    if (words(list).empty()) return out;
    std::istringstream runs(list);
    bool host_run_seen = false;
    for (std::string run; std::getline(runs, run, ';');) {
      std::string supplier;
      const size_t colon = run.find(':');
      if (colon != std::string::npos) {
        std::vector<std::string> who = words(run.substr(0, colon));
        if (who.size() != 1 || !is_identifier(who[0])) fail(d.line, d.name + ": expected `helper:` before a run");
        supplier = who[0];
        run = run.substr(colon + 1);
      } else if (host_run_seen) {
        fail(d.line, d.name + ": only one run of parameters is the host's, the others name their launch helper");
      } else {
        host_run_seen = true;
      }
      std::istringstream items(run);
      for (std::string item; std::getline(items, item, ',');) out.push_back(param(item, supplier, d));
    }
    return out;
  }

  Param param(const std::string& item, const std::string& supplier, const Declaration& d) const {
    static const std::map<std::string, Param::Kind> kinds = {
        {"in", Param::In}, {"out", Param::Out}, {"local", Param::Local}};
    std::vector<std::string> w = words(item);
    Param p;
    p.supplier = supplier;
    if (w.empty()) fail(d.line, d.name + ": an empty parameter");
    auto kind = kinds.find(w[0]);
    if (kind != kinds.end()) {
      p.kind = kind->second;
      w.erase(w.begin());
    }
    if (!w.empty() && w[0] == "unrestricted" && (p.kind == Param::In || p.kind == Param::Out)) {
      p.restricted = false;
      w.erase(w.begin());
    }
    if (w.size() != 2 || !is_identifier(w[0]) || !is_identifier(w[1]))
      fail(d.line, d.name + ": `" + item + "` is not `[in|out|local] [unrestricted] type name`");
    p.type = w[0];
    p.name = w[1];
    if (p.kind == Param::Value && !value_types().count(p.type))
      fail(d.line, d.name + ": `" + p.type + "` is no value type a kernel takes here");
    if (p.kind == Param::Local && !supplier.empty())
      fail(d.line, d.name + ": local memory is the host's to size");
    return p;
  }

  std::string text_;
  std::string file_;
  size_t pos_ = 0;
  int line_ = 1;
};

}  // namespace

std::vector<Declaration> parse_declarations(const std::string& text, const std::string& file) {
  std::vector<Declaration> out = Parser(text, file).parse();
  std::map<std::string, int> seen;
  for (const Declaration& d : out) {
    if (!seen.emplace(d.name, d.line).second)
      throw std::runtime_error(file + ":" + std::to_string(d.line) + ": " + d.name + " is declared twice (line " +
                               std::to_string(seen[d.name]) + ")");
    std::map<std::string, int> names;
    for (const Param& p : d.params)
      if (++names[p.name] > 1)
        throw std::runtime_error(file + ":" + std::to_string(d.line) + ": " + d.name + ": two parameters named " +
                                 p.name);
  }
  return out;
}

bool declares(const Declaration& d, const std::string& kernel) {
  for (const std::string& k : d.kernels) {
    if (k == kernel) return true;
    if (k.back() == '*' && kernel.size() >= k.size() && kernel.compare(0, k.size() - 1, k, 0, k.size() - 1) == 0)
      return true;
  }
  return false;
}

std::string opencl_param(const Param& p) {
  const std::string restrict_ = p.restricted ? " restrict " : " ";
  switch (p.kind) {
    case Param::Value:
      return "const " + p.type + " " + p.name;
    case Param::In:
      return "__global const " + p.type + "*" + restrict_ + p.name;
    case Param::Out:
      return "__global " + p.type + "*" + restrict_ + p.name;
    case Param::Local:
      return "__local " + p.type + "* " + p.name;
  }
  return {};
}

std::string opencl_param_list(const Declaration& d) {
  std::string out;
  for (const Param& p : d.params) out += (out.empty() ? "" : ", ") + opencl_param(p);
  return out;
}

std::string host_field_type(const Param& p) {
  if (p.kind == Param::Value) return value_types().at(p.type).field;
  return p.kind == Param::Local ? "size_t" : "cl_mem";
}

std::string host_pack_expression(const Param& p) {
  if (p.kind == Param::Local) return "KernelArg::local(" + p.name + "_bytes.value)";
  if (p.kind != Param::Value) return "KernelArg::buffer(" + p.name + ".value)";
  std::string pattern = value_types().at(p.type).pack;
  return pattern.replace(pattern.find("%s"), 2, p.name);
}

}  // namespace clg::kernel_args
