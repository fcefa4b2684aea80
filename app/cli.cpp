#include "app/cli.h"

#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <stdexcept>

#include "runtime/cl_error.h"

namespace clg::cli {

namespace {

// Shortest decimal form that reads back as the same double ("0.0001", "10", "1e-06").
std::string show(double v) {
  char buf[64];
  for (int digits = 1; digits <= 17; ++digits) {
    std::snprintf(buf, sizeof buf, "%.*g", digits, v);
    if (std::strtod(buf, nullptr) == v) break;
  }
  if (std::fabs(v) >= 1 && std::fabs(v) < 1e15 && v == std::floor(v)) std::snprintf(buf, sizeof buf, "%.0f", v);
  return buf;
}

std::string join_or(const std::vector<std::string>& words) {
  std::string out;
  for (size_t i = 0; i < words.size(); ++i)
    out += (i == 0 ? "" : i + 1 == words.size() ? " or " : ", ") + words[i];
  return out;
}

// Exactly an integer (no sign other than '-', no spaces, no exponent), in range of int64.
bool parse_integer(const std::string& v, int64_t* out) {
  const char* end = v.data() + v.size();
  auto r = std::from_chars(v.data(), end, *out);
  return r.ec == std::errc() && r.ptr == end;
}

// A finite decimal number, all of the string.
bool parse_number(const std::string& v, double* out) {
  if (v.empty() || std::isspace(static_cast<unsigned char>(v[0]))) return false;
  char* end = nullptr;
  *out = std::strtod(v.c_str(), &end);
  return end == v.c_str() + v.size() && std::isfinite(*out);
}

bool switch_value(const std::string& v, bool* out) {
  if (v == "on" || v == "1" || v == "true") return *out = true, true;
  if (v == "off" || v == "0" || v == "false") return *out = false, true;
  return false;
}

bool check_only = false;

}  // namespace

void set_check_only(bool on) { check_only = on; }

const char* type_name(Type t) {
  switch (t) {
    case Type::Flag: return "flag";
    case Type::Text: return "text";
    case Type::Switch: return "switch";
    case Type::Choice: return "choice";
    case Type::Integer: return "integer";
    case Type::Number: return "number";
  }
  return "?";
}

std::string Option::accepts() const {
  switch (type) {
    case Type::Flag: return "no value";
    case Type::Text: return "a value";
    case Type::Switch: return "on or off";
    case Type::Choice: return join_or(choices);
    case Type::Integer: {
      std::string range = "[" + std::to_string(imin) + ", " + std::to_string(imax) + "]";
      return multiple > 1 ? "a multiple of " + std::to_string(multiple) + " in " + range : "an integer in " + range;
    }
    case Type::Number:
      return "a number in " + std::string(lo_open ? "(" : "[") + show(lo) + ", " + show(hi) + (hi_open ? ")" : "]");
  }
  return "";
}

void Option::check(const std::string& subject, const std::string& v) const {
  bool ok = true;
  if (type == Type::Switch) {
    bool b;
    ok = switch_value(v, &b);
  } else if (type == Type::Choice) {
    ok = false;
    for (const auto& c : choices) ok = ok || c == v;
  } else if (type == Type::Integer) {
    int64_t x;
    ok = parse_integer(v, &x) && x >= imin && x <= imax && x % multiple == 0;
  } else if (type == Type::Number) {
    double x;
    ok = parse_number(v, &x) && (lo_open ? x > lo : x >= lo) && (hi_open ? x < hi : x <= hi);
  }
  if (!ok) throw Error(subject + " expects " + accepts() + ", got '" + v + "'");
}

nlohmann::json Option::to_json() const {
  nlohmann::json j = {{"name", name}, {"type", type_name(type)}, {"placeholder", value},
                      {"default", default_value}, {"help", help}, {"accepts", accepts()}};
  if (type == Type::Integer) j.update({{"min", imin}, {"max", imax}, {"multiple", multiple}});
  if (type == Type::Number) j.update({{"min", lo}, {"max", hi}, {"min_open", lo_open}, {"max_open", hi_open}});
  if (type == Type::Choice) j["choices"] = choices;
  return j;
}

Option flag(std::string name, std::string help) {
  Option o;
  o.name = std::move(name), o.help = std::move(help), o.type = Type::Flag;
  return o;
}

Option text(std::string name, std::string placeholder, std::string help, std::string default_value) {
  Option o;
  o.name = std::move(name), o.value = std::move(placeholder), o.help = std::move(help);
  o.default_value = std::move(default_value);
  return o;
}

Option on_off(std::string name, std::string help, std::string default_value) {
  Option o = text(std::move(name), "on|off", std::move(help), std::move(default_value));
  o.type = Type::Switch;
  return o;
}

Option choice(std::string name, std::string help, std::string default_value, std::vector<std::string> choices) {
  // A long list goes in the help's notes instead.
  std::string placeholder = choices.size() > 3 ? "NAME" : "";
  for (size_t i = 0; i < choices.size() && choices.size() <= 3; ++i) placeholder += (i ? "|" : "") + choices[i];
  Option o = text(std::move(name), placeholder, std::move(help), std::move(default_value));
  o.type = Type::Choice;
  o.choices = std::move(choices);
  return o;
}

Option integer(std::string name, std::string placeholder, std::string help, std::string default_value, int64_t imin,
               int64_t imax, int64_t multiple) {
  Option o = text(std::move(name), std::move(placeholder), std::move(help), std::move(default_value));
  o.type = Type::Integer;
  o.imin = imin, o.imax = imax, o.multiple = multiple;
  return o;
}

Option number(std::string name, std::string placeholder, std::string help, std::string default_value, Bounds b) {
  Option o = text(std::move(name), std::move(placeholder), std::move(help), std::move(default_value));
  o.type = Type::Number;
  o.lo = b.lo, o.hi = b.hi, o.lo_open = b.lo_open, o.hi_open = b.hi_open;
  return o;
}

Args::Args(std::string command, std::string summary, std::vector<Option> options)
    : command_(std::move(command)), summary_(std::move(summary)), options_(std::move(options)) {
  options_.push_back(::clg::cli::flag("help", "show this help"));
  for (const auto& o : options_)
    if (!o.default_value.empty() && o.type != Type::Flag) o.check(command_ + ": the default of --" + o.name, o.default_value);
}

const Option& Args::find(const std::string& name) const {
  for (const auto& o : options_)
    if (o.name == name) return o;
  throw Error(command_ + ": unknown option --" + name + " (see clgraph " + command_ + " --help)");
}

bool Args::parse(int argc, char** argv) {
  for (int i = 0; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "-h") a = "--help";
    if (a.rfind("--", 0) != 0 || a.size() == 2)
      throw Error(command_ + ": unexpected argument '" + a + "' (options start with --; see clgraph " + command_ +
                  " --help)");
    std::string name = a.substr(2), value;
    auto eq = name.find('=');
    bool inline_value = eq != std::string::npos;
    if (inline_value) {
      value = name.substr(eq + 1);
      name = name.substr(0, eq);
    }
    const Option& o = find(name);
    if (o.type == Type::Flag) {
      if (inline_value) throw Error(command_ + ": --" + name + " takes no value");
      value = "1";
    } else {
      if (!inline_value) {
        if (i + 1 >= argc) throw Error(command_ + ": --" + name + " needs a value (" + o.value + ")");
        value = argv[++i];
      }
      o.check(command_ + ": --" + name, value);
    }
    values_[name] = value;
  }
  if (check_only) return false;
  if (given("help")) {
    std::fputs(help().c_str(), stdout);
    return false;
  }
  return true;
}

const Option& Args::typed(const std::string& name, Type t) const {
  const Option& o = find(name);
  if (o.type != t)
    throw std::logic_error(command_ + ": --" + name + " is a " + type_name(o.type) + " option, read as a " +
                           type_name(t));
  return o;
}

bool Args::flag(const std::string& name) const {
  typed(name, Type::Flag);
  return given(name);
}

std::string Args::str(const std::string& name) const {
  const Option& o = find(name);
  auto it = values_.find(name);
  return it == values_.end() ? o.default_value : it->second;
}

int64_t Args::integer(const std::string& name) const {
  typed(name, Type::Integer);
  int64_t v = 0;
  if (!parse_integer(str(name), &v)) throw std::logic_error(command_ + ": --" + name + " has no value to read");
  return v;
}

double Args::number(const std::string& name) const {
  typed(name, Type::Number);
  double v = 0;
  if (!parse_number(str(name), &v)) throw std::logic_error(command_ + ": --" + name + " has no value to read");
  return v;
}

bool Args::on(const std::string& name) const {
  typed(name, Type::Switch);
  bool b = false;
  if (!switch_value(str(name), &b)) throw std::logic_error(command_ + ": --" + name + " has no value to read");
  return b;
}

std::string Args::help() const {
  std::string out = "usage: clgraph " + command_ + " [options]\n\n" + summary_ + "\n\noptions:\n";
  for (const auto& o : options_) {
    std::string left = "  --" + o.name + (o.value.empty() ? "" : " " + o.value);
    std::string notes;
    if (!o.default_value.empty()) notes = "default: " + o.default_value;
    if (o.type == Type::Integer || o.type == Type::Number || (o.type == Type::Choice && o.value == "NAME"))
      notes += (notes.empty() ? "" : "; ") + o.accepts();
    char line[640];
    std::snprintf(line, sizeof line, "%-28s %s%s\n", left.c_str(), o.help.c_str(),
                  notes.empty() ? "" : (" (" + notes + ")").c_str());
    out += line;
  }
  return out;
}

nlohmann::json Args::to_json() const {
  nlohmann::json opts = nlohmann::json::array();
  for (const auto& o : options_) opts.push_back(o.to_json());
  return {{"command", command_}, {"summary", summary_}, {"options", opts}};
}

}  // namespace clg::cli
