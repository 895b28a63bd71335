"""The processes behind `ar-puppeteer <command>`: one tyro CLI each."""
