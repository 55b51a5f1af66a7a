"""Running the console script in a child process that reports, at exit, every module it had
loaded: how tests tell what a command pulled in, whatever the machine's speed."""

# ARGV = MODULES_FILE ARGS...: cli.main.main (what `rover-vision` runs) on ARGS, then the
# sorted names of sys.modules written to MODULES_FILE as JSON
MODULES_AT_EXIT = (
    "import atexit, json, sys\n"
    "out = sys.argv.pop(1)\n"
    "def report():\n"
    "    with open(out, 'w') as file:\n"
    "        json.dump(sorted(sys.modules), file)\n"
    "atexit.register(report)  # first registered: runs last\n"
    "sys.argv = ['rover-vision', *sys.argv[1:]]\n"
    "from roverpipeline.cli.main import main\n"
    "main()\n"
)
