#pragma once
// A small declarative option parser: each subcommand declares its options
// with their types and accepted ranges, which gives --help text, the
// `clgraph options` listing, and one place where every value is checked:
// an unknown option, a malformed number, NaN, infinity or a value out of
// range is an error naming the option and what it accepts, before the
// command does any work.
#include <cstdint>
#include <map>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace clg::cli {

enum class Type {
  Flag,     // no value
  Text,     // any string (paths, device selectors)
  Switch,   // on | off (also true/false, 1/0)
  Choice,   // one of `choices`
  Integer,  // an integer in [imin, imax], a multiple of `multiple`
  Number,   // a finite number between lo and hi
};
const char* type_name(Type t);

struct Option {
  std::string name;           // without the leading dashes
  std::string value;          // placeholder for the value; empty for a flag
  std::string help;
  std::string default_value;  // empty: not given unless on the command line
  Type type = Type::Text;
  int64_t imin = 0, imax = 0, multiple = 1;
  double lo = 0, hi = 0;
  bool lo_open = false, hi_open = false;  // Number: the end itself is excluded
  std::vector<std::string> choices;

  // What the option accepts, as the errors and the help say it:
  // "an integer in [1, 100000]", "a number in (0, 1]", "on or off", ...
  std::string accepts() const;
  // Throws clg::Error "<subject> expects <accepts()>, got 'v'" unless v is
  // acceptable; the subject names the option ("train: --lr").
  void check(const std::string& subject, const std::string& v) const;
  nlohmann::json to_json() const;
};

Option flag(std::string name, std::string help);
Option text(std::string name, std::string placeholder, std::string help, std::string default_value = "");
Option on_off(std::string name, std::string help, std::string default_value);
Option choice(std::string name, std::string help, std::string default_value, std::vector<std::string> choices);
Option integer(std::string name, std::string placeholder, std::string help, std::string default_value, int64_t imin,
               int64_t imax, int64_t multiple = 1);
struct Bounds {
  double lo, hi;
  bool lo_open = false, hi_open = false;
};
Option number(std::string name, std::string placeholder, std::string help, std::string default_value, Bounds b);

// While on, Args::parse checks every value as usual and then returns false
// without printing help: the command stops before doing anything.
// `clgraph options --check` runs the commands' own parsing this way.
void set_check_only(bool on);

class Args {
 public:
  // Every option's default must be acceptable (a programming error otherwise).
  Args(std::string command, std::string summary, std::vector<Option> options);
  // Checks every value against its option; returns false when --help was
  // asked for (the help has been printed).
  bool parse(int argc, char** argv);
  bool flag(const std::string& name) const;
  std::string str(const std::string& name) const;
  int64_t integer(const std::string& name) const;
  double number(const std::string& name) const;
  bool on(const std::string& name) const;  // a Switch
  bool given(const std::string& name) const { return values_.count(name) != 0; }
  std::string help() const;
  const std::string& command() const { return command_; }
  const std::vector<Option>& options() const { return options_; }
  const Option& find(const std::string& name) const;
  nlohmann::json to_json() const;  // the command's option table

 private:
  const Option& typed(const std::string& name, Type t) const;
  std::string command_, summary_;
  std::vector<Option> options_;
  std::map<std::string, std::string> values_;
};

}  // namespace clg::cli
