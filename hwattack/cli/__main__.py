from hwattack.cli import app

app(prog_name="hwattack")
